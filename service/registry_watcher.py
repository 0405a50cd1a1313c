"""Keeps this worker's planner models in step with the bundle registry.

The registry (memory or Redis) says which version of each bundle id is active and bumps a
generation number on every change. ``RegistryWatcher.run`` follows ``registry.watch`` (an
announcement channel backed by polling every ``poll_s`` ≤ 0.5 s), and on each new generation
builds a complete new ``ModelSet`` off to the side and then swaps one reference, so a request
sees either the old set or the new one, never a mix, and every worker serves an activation
within a second. If anything about the new set fails to load, the old set keeps serving and the
failure is logged; the next generation (or a retry every ``retry_s``) tries again.

Loaded bundles are cached by ``id@version`` and content hash, so a swap re-reads only what
changed. ``vet`` is the gate every bundle passes before it may go live: the loader's checks
against this node (network fingerprint, feature spec) and a smoke inference on its network.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable, Mapping
from typing import Any

from models.bundle import LoadedBundle, load_bundle_bytes
from models.errors import BundleError
from models.errors import EdgerouteError
from models.features import feature_spec
from models.network import RoadNetwork
from models.snapshot import Snapshot
from service.cancellation import raise_if_cancelling
from service.planner import ActiveModel, ModelSet, Planner

log = logging.getLogger("edgeroute.service.models")


class RegistryWatcher:
    """The current ``ModelSet`` of this worker, rebuilt when the registry's generation changes."""

    def __init__(
        self,
        registry: Any,
        network: RoadNetwork,
        planner: Planner,
        snapshot: Callable[[], Snapshot],
        *,
        poll_s: float = 0.25,
        retry_s: float = 5.0,
        reseed: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        """``reseed`` puts the shipped bundles back into a registry that lost its data."""
        self.registry = registry
        self.reseed = reseed
        self._recovering = False
        self.network = network
        self.planner = planner
        self._snapshot = snapshot
        self.poll_s = poll_s
        self.retry_s = retry_s
        self._current = ModelSet()
        self.generation: int | None = None
        self.last_error: str | None = None
        self.swaps = 0
        self._cache: dict[tuple[str, int, str], LoadedBundle] = {}
        self._lock = asyncio.Lock()
        self._feature_spec = feature_spec()

    @property
    def current(self) -> ModelSet:
        return self._current

    # ---- checks --------------------------------------------------------------------------

    def load_checked(self, archive: bytes) -> LoadedBundle:
        """The loader's checks, against this node's network and feature spec (BundleError)."""
        return load_bundle_bytes(archive, expected_fingerprint=self.network.fingerprint, expected_feature_spec=self._feature_spec)

    def vet(self, archive: bytes) -> tuple[LoadedBundle, ActiveModel]:
        """``load_checked``, then a smoke inference on the latest snapshot; BundleError when either fails."""
        bundle = self.load_checked(archive)
        model = ActiveModel.from_bundle(bundle)
        self.planner.smoke_test(model, self._snapshot())
        return bundle, model

    # ---- building sets -------------------------------------------------------------------

    async def _bundle(self, bundle_id: str, version: int) -> LoadedBundle:
        record = await self.registry.get(bundle_id, version)
        if record is None:
            raise BundleError(f"the registry lists {bundle_id}@{version} as active but holds no such bundle")
        key = (bundle_id, version, record.sha256)
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        archive = await self.registry.archive(bundle_id, version)
        if archive is None:
            raise BundleError(f"the registry has no archive for {bundle_id}@{version}")
        bundle = await asyncio.to_thread(self.load_checked, archive)
        self._cache[key] = bundle
        return bundle

    async def build(self, active: Mapping[str, int]) -> ModelSet:
        """The ModelSet of the given active versions (BundleError when it cannot be built)."""
        bundles = [await self._bundle(bundle_id, version) for bundle_id, version in sorted(active.items())]
        return await asyncio.to_thread(ModelSet.from_bundles, bundles)

    async def prospective(self, bundle_id: str, version: int | None) -> ModelSet:
        """The set that would serve if ``bundle_id`` were at ``version`` (None: deactivated)."""
        active = dict(await self.registry.active())
        if version is None:
            active.pop(bundle_id, None)
        else:
            active[bundle_id] = version
        return await self.build(active)

    async def refresh(self) -> bool:
        """Rebuild from the registry if its generation moved; True when a new set was swapped in."""
        async with self._lock:
            try:
                generation = await self.registry.generation()
                if generation == self.generation:
                    return False
                if self.generation is not None and generation < self.generation:
                    await self._store_lost(generation)
                    generation = await self.registry.generation()
                active = await self.registry.active()
                if self._recovering and not active and self.reseed is not None:
                    await self.reseed()  # the last attempt put nothing back: try again
                    active = await self.registry.active()
                new_set = await self.build(active)
                if self._recovering and new_set.empty and not self._current.empty:
                    raise BundleError(f"the registry is empty after losing its data (generation {generation}); the shipped bundles are not back yet")
            except (EdgerouteError, ValueError) as exc:
                message = f"kept the models serving ({self.describe()}): could not load the registry's active set: {exc}"
                if message != self.last_error:
                    log.error(message)
                self.last_error = message
                return False
            self._recovering = False
            self._current = new_set
            self.generation = generation
            self.swaps += 1
            self.last_error = None
            live = {(m.manifest.id, m.manifest.version, m.manifest.kind) for m in new_set.models}
            self._cache = {k: v for k, v in self._cache.items() if (k[0], k[1], v.manifest.kind) in live}
            log.info("serving models (generation %d): %s", generation, self.describe())
            return True

    async def _store_lost(self, generation: int) -> None:
        """The generation went back: the store lost its data (a Redis restarted without persistence).

        An older generation is never served in place of the current one: the current set keeps
        serving, the shipped bundles are put back (``reseed``), and only a set that is not empty
        replaces it. Bundles uploaded since start-up are gone from the store and must be uploaded
        again; with persistence (AOF, as docker-compose.yml runs Redis) nothing is lost.
        """
        log.warning(
            "the bundle registry's generation went back from %s to %d: the store lost its data (a Redis restart "
            "without persistence?); serving %s meanwhile and re-seeding the shipped bundles",
            self.generation, generation, self.describe(),
        )  # fmt: skip
        self._recovering = True
        self.generation = None
        if self.reseed is not None:
            await self.reseed()

    def describe(self) -> str:
        refs = [m.ref for m in self._current.models]
        return ", ".join(refs) if refs else "none"

    async def run(self) -> None:
        """Follow the registry until cancelled (a background task of the app)."""
        while True:
            raise_if_cancelling()
            try:
                # aclosing: a break or a cancellation during refresh() closes the watch (and its
                # pub/sub connection) here, not later in a garbage-collection hook of a closing loop.
                async with contextlib.aclosing(self.registry.watch(poll_s=self.poll_s)) as generations:
                    async for _generation in generations:
                        await self.refresh()
                        if self.last_error is not None:
                            break  # retry below, even if no new generation is announced
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("registry watch failed; retrying")
            # Re-entering watch() yields the current generation at once, which retries the load.
            await asyncio.sleep(self.retry_s if self.last_error is not None else self.poll_s)
