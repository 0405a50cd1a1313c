"""Model bundles: one zip archive holding ``manifest.json`` and ``weights.safetensors``.

No pickle anywhere: the manifest is JSON checked by a strict schema, the weights are safetensors
(a JSON header plus raw tensor bytes). ``load_bundle`` checks, in order, and stops at the first
failure with a message that says what is wrong:

1. the archive: a readable zip with exactly the two members, each under its size limit, unencrypted
   and stored or compressed in a method this Python reads;
2. the manifest: JSON, the schema (unknown or missing fields, bounds), the format version;
3. the weights: safetensors that parse, with exactly the tensor names, shapes and dtypes that the
   manifest's architecture builds, and only finite values;
4. compatibility with this node: the feature spec the code computes, and the network fingerprint.
"""

from __future__ import annotations

import io
import json
import lzma
import zipfile
import zlib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from models.atomic_write import write_atomic
from models.errors import BundleError

if TYPE_CHECKING:
    from models.preferences import PreferenceVector
    from models.rewards import RewardWeights

FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
WEIGHTS_NAME = "weights.safetensors"
MAX_MANIFEST_BYTES = 256 * 1024
MAX_WEIGHTS_BYTES = 64 * 1024 * 1024


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RewardWeightsSpec(_Strict):
    satisfaction: float = Field(ge=0, le=1)
    time: float = Field(ge=0, le=1)
    flow: float = Field(ge=0, le=1)


class TrainingSummary(_Strict):
    episodes: int = Field(ge=0)
    best_eval_reward: float
    seed: int
    date: datetime
    scenario: str = ""
    period: str = ""
    episodes_per_minute: float | None = Field(default=None, ge=0)
    parent: str | None = None  # "id@version" of the bundle this one was fine-tuned from


class BundleManifest(_Strict):
    format_version: int
    id: str = Field(pattern=r"^[a-z0-9][a-z0-9._-]{0,63}$")
    version: int = Field(ge=1)
    kind: Literal["generic", "preference"]
    attribute_vector: dict[str, str] | None = None
    priorities: tuple[str, ...] = ()
    reward_weights: RewardWeightsSpec
    k: int = Field(ge=1, le=16)
    architecture: dict[str, int | float | str | bool]
    feature_spec: dict[str, object]
    network_fingerprint: str = Field(pattern=r"^[0-9a-f]{64}$")
    training: TrainingSummary

    @field_validator("format_version")
    @classmethod
    def _known_format(cls, v: int) -> int:
        if v != FORMAT_VERSION:
            raise ValueError(f"format_version {v} is not supported; this node reads version {FORMAT_VERSION}")
        return v

    @property
    def ref(self) -> str:
        return f"{self.id}@{self.version}"

    def preference_vector(self) -> PreferenceVector | None:
        """The attribute vector h_v with its priorities (None for a bundle without one)."""
        from models.errors import PreferenceError
        from models.preferences import PreferenceVector

        if self.attribute_vector is None and not self.priorities:
            return None
        try:
            return PreferenceVector.from_dict({**(self.attribute_vector or {}), "priorities": list(self.priorities)})
        except PreferenceError as exc:
            raise BundleError(f"bundle {self.ref} attribute_vector/priorities: {exc}") from None

    def weights(self) -> RewardWeights:
        """The reward weights ω the model was trained with."""
        from models.rewards import RewardWeights

        try:
            return RewardWeights.from_dict(self.reward_weights.model_dump())
        except ValueError as exc:  # its messages start "reward weights ..."
            raise BundleError(f"bundle {self.ref} {exc}") from None


@dataclass(frozen=True)
class LoadedBundle:
    manifest: BundleManifest
    state_dict: dict[str, torch.Tensor]
    sha256: str


def expected_tensors(architecture: dict[str, object]) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Tensor names, shapes and dtypes that the architecture builds."""
    from models.qnet import QNetConfig, RouteQNetwork

    try:
        config = QNetConfig.from_dict(architecture)
    except (TypeError, ValueError) as exc:  # from_dict names unknown keys; __post_init__ bad values
        raise BundleError(f"manifest architecture does not describe a RouteQNetwork: {exc}") from None
    # On the meta device the layers get shapes but no storage, so a manifest that claims a huge
    # architecture cannot make the loader allocate it.
    with torch.device("meta"):
        model = RouteQNetwork(config)
    return {name: (tuple(t.shape), t.dtype) for name, t in model.state_dict().items()}


def save_bundle(path: str | Path, manifest: BundleManifest, state_dict: dict[str, torch.Tensor]) -> Path:
    """Write the archive atomically (temp file, fsync, then rename).

    The archive is run through the loader's checks first, so a bundle that could not be loaded
    (wrong tensors, a preference bundle without its vector, ...) raises ``BundleError`` here and
    nothing is written.
    """
    from safetensors.torch import save

    path = Path(path)
    weights = save({k: v.detach().contiguous().cpu() for k, v in state_dict.items()})
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(MANIFEST_NAME, manifest.model_dump_json(indent=2))
        zf.writestr(WEIGHTS_NAME, weights)
    load_bundle_bytes(buf.getvalue())
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, buf.getvalue(), mode=0o644)  # a bundle is meant to be shipped and read by others
    return path


def _read_members(data: bytes) -> tuple[bytes, bytes]:
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile:
        raise BundleError("bundle is not a zip archive (expected manifest.json + weights.safetensors)") from None
    with zf:
        names = [i.filename for i in zf.infolist()]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            # Readers disagree on which copy of a repeated name counts; accept none.
            raise BundleError(f"bundle holds more than one member named {duplicated}; each member must appear once")
        infos = {i.filename: i for i in zf.infolist()}
        extra = sorted(set(infos) - {MANIFEST_NAME, WEIGHTS_NAME})
        if extra:
            raise BundleError(f"bundle holds unexpected members {extra}; only {MANIFEST_NAME} and {WEIGHTS_NAME} are allowed")
        for name, limit in ((MANIFEST_NAME, MAX_MANIFEST_BYTES), (WEIGHTS_NAME, MAX_WEIGHTS_BYTES)):
            if name not in infos:
                raise BundleError(f"bundle lacks {name}")
            if infos[name].file_size > limit:
                raise BundleError(f"{name} is {infos[name].file_size} bytes; the limit is {limit}")
            if infos[name].flag_bits & _ZIP_ENCRYPTED_FLAG:
                raise BundleError(
                    f"bundle member {name} is encrypted; bundles are read without a password, "
                    "so write the archive unencrypted (as save_bundle does)"
                )
            if infos[name].compress_type not in _READABLE_COMPRESSION:
                raise BundleError(
                    f"bundle member {name} uses zip compression method {infos[name].compress_type}, which this "
                    "node cannot read; write the archive with deflate or no compression (as save_bundle does)"
                )
        return _read_member(zf, MANIFEST_NAME, MAX_MANIFEST_BYTES), _read_member(zf, WEIGHTS_NAME, MAX_WEIGHTS_BYTES)


# Bit 0 of a zip entry's general-purpose flags marks it encrypted (PKWARE APPNOTE 4.4.4).
_ZIP_ENCRYPTED_FLAG = 0x1
# Deflate and stored only: zipfile streams deflate in bounded pieces, but hands a bzip2 or LZMA
# member's compressed chunks to the decompressor whole, and a few kilobytes of bzip2 can expand to
# gigabytes in one call, whatever the reader asks for.
_READABLE_COMPRESSION = frozenset({zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED})


def _read_member(zf: zipfile.ZipFile, name: str, limit: int) -> bytes:
    """The member's bytes, read as a stream and refused past ``limit``: the sizes in the archive's
    directory are the uploader's word, and a bomb that understates them would otherwise be
    decompressed whole into memory before any check."""
    try:
        chunks: list[bytes] = []
        size = 0
        with zf.open(name) as member:
            while chunk := member.read(min(1 << 20, limit + 1 - size)):
                chunks.append(chunk)
                size += len(chunk)
                if size > limit:
                    raise BundleError(f"{name} decompresses to more than {limit} bytes (the limit); the archive understates its size")
        return b"".join(chunks)
    # A damaged member surfaces as whatever its decompressor raises (zlib.error for deflate,
    # LZMAError, OSError for bzip2), a CRC or header mismatch as BadZipFile; RuntimeError and
    # NotImplementedError are zipfile's answer to an encryption flag or a compression method it
    # cannot handle that slipped past the checks above (e.g. only in the local header, or a
    # decompressor module missing from this Python).
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, lzma.LZMAError, RuntimeError, NotImplementedError) as exc:
        raise BundleError(
            f"bundle archive is corrupt: {name} cannot be extracted ({type(exc).__name__}: {exc}); "
            "re-download or re-export the bundle"
        ) from None


def _parse_manifest(raw: bytes) -> BundleManifest:
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"manifest.json is not valid JSON: {exc}") from None
    except RecursionError:
        raise BundleError("manifest.json nests too deeply to read; a manifest is a flat object of a few levels") from None
    try:
        return BundleManifest.model_validate(doc)
    except RecursionError:
        raise BundleError("manifest.json nests too deeply to validate; a manifest is a flat object of a few levels") from None
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "manifest"
        raise BundleError(f"manifest.json: {where}: {first['msg']} ({exc.error_count()} problem(s) in all)") from None


def _parse_weights(raw: bytes, manifest: BundleManifest) -> dict[str, torch.Tensor]:
    from safetensors.torch import load

    # A safetensors file opens with an 8-byte header length and then the JSON header's "{"; a
    # pickle opens with PROTO (0x80) and a protocol number. Checking both keeps a valid file whose
    # header length happens to start with byte 0x80 from being taken for a pickle.
    is_safetensors_layout = len(raw) >= 9 and raw[8:9] == b"{"
    if not is_safetensors_layout and raw[:1] == b"\x80" and raw[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        raise BundleError("weights.safetensors looks like a pickle; only safetensors weights are accepted")
    if raw[:4] == b"PK\x03\x04":
        raise BundleError(
            "weights.safetensors looks like a torch.save archive (pickle inside); "
            "write the weights with safetensors.torch.save, as save_bundle does"
        )
    try:
        tensors = load(raw)
    except Exception as exc:  # safetensors raises its own SafetensorError
        raise BundleError(f"weights.safetensors is not valid safetensors: {exc}") from None
    expected = expected_tensors(manifest.architecture)
    missing, unexpected = sorted(set(expected) - set(tensors)), sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise BundleError(f"weights do not match the architecture: missing {missing[:5]}, unexpected {unexpected[:5]}")
    for name, (shape, dtype) in expected.items():
        t = tensors[name]
        if tuple(t.shape) != shape:
            raise BundleError(f"tensor {name} has shape {tuple(t.shape)}; the architecture needs {shape}")
        if t.dtype != dtype:
            raise BundleError(f"tensor {name} has dtype {t.dtype}; the architecture needs {dtype}")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise BundleError(f"tensor {name} holds NaN or infinite values")
    return tensors


def load_bundle_bytes(
    data: bytes,
    *,
    expected_fingerprint: str | None = None,
    expected_feature_spec: dict[str, object] | None = None,
) -> LoadedBundle:
    """Validate and load a bundle from memory (uploads) — see the module docstring for the checks."""
    import hashlib

    manifest_raw, weights_raw = _read_members(data)
    manifest = _parse_manifest(manifest_raw)
    # Checked before the weights: another feature spec also means other tensor shapes, and the
    # spec says why (and what to do) where a shape mismatch would not.
    if expected_feature_spec is not None and manifest.feature_spec != expected_feature_spec:
        differing = sorted(
            key
            for key in set(manifest.feature_spec) | set(expected_feature_spec)
            if manifest.feature_spec.get(key) != expected_feature_spec.get(key)
        )
        raise BundleError(
            f"bundle {manifest.ref} was trained with feature spec version "
            f"{manifest.feature_spec.get('version')!r}; this node computes {expected_feature_spec.get('version')!r} "
            f"(differing entries: {', '.join(differing)}); retrain the model with this code's features"
        )
    state_dict = _parse_weights(weights_raw, manifest)
    if expected_fingerprint is not None and manifest.network_fingerprint != expected_fingerprint:
        raise BundleError(
            f"bundle {manifest.ref} was trained on network {manifest.network_fingerprint[:12]}…, "
            f"but this node runs {expected_fingerprint[:12]}…; retrain it on this scenario"
        )
    if manifest.kind == "preference" and not manifest.attribute_vector:
        raise BundleError(f"preference bundle {manifest.ref} has no attribute_vector")
    manifest.preference_vector()
    manifest.weights()
    return LoadedBundle(manifest=manifest, state_dict=state_dict, sha256=hashlib.sha256(data).hexdigest())


def load_bundle(path: str | Path, **expect: object) -> LoadedBundle:
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a bundle file" if path.is_dir() else "does not exist"
        raise BundleError(f"bundle file {path} {what}")
    return load_bundle_bytes(path.read_bytes(), **expect)  # type: ignore[arg-type]


def utc_now() -> datetime:
    return datetime.now(timezone.utc).replace(microsecond=0)
