"""Model bundles: round trip, atomic save, and one specific message for every way a bundle is bad."""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import zipfile
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

import pytest
import torch
from safetensors.torch import save as save_safetensors

import models.bundle as bundle_module
from models.bundle import (
    MANIFEST_NAME,
    WEIGHTS_NAME,
    BundleManifest,
    TrainingSummary,
    expected_tensors,
    load_bundle,
    load_bundle_bytes,
    save_bundle,
)
from models.errors import BundleError, EdgerouteError
from models.features import FEATURE_SPEC_VERSION, feature_spec
from models.qnet import QNetConfig, RouteQNetwork

ARCH = QNetConfig(hidden_size=8, num_layers=1, head_hidden=8)
FINGERPRINT = "ab" * 32
OTHER_FINGERPRINT = "cd" * 32


def make_manifest(**changes: Any) -> BundleManifest:
    fields: dict[str, Any] = dict(
        format_version=1,
        id="dpm-v1",
        version=2,
        kind="preference",
        attribute_vector={"road_type": "straight", "lanes": "two", "complexity": "simple", "traffic": "low"},
        priorities=("road_type", "lanes"),
        reward_weights={"satisfaction": 0.6, "time": 0.3, "flow": 0.1},
        k=4,
        architecture=ARCH.to_dict(),
        feature_spec=feature_spec(),
        network_fingerprint=FINGERPRINT,
        training=TrainingSummary(
            episodes=120, best_eval_reward=0.71, seed=3, date=datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc),
            scenario="default", period="morning", episodes_per_minute=4.5, parent="generic@1",
        ),
    )
    fields.update(changes)
    return BundleManifest(**fields)


def make_weights(seed: int = 0) -> dict[str, torch.Tensor]:
    torch.manual_seed(seed)
    return RouteQNetwork(ARCH).state_dict()


def manifest_doc(**changes: Any) -> dict[str, Any]:
    return json.loads(make_manifest(**changes).model_dump_json())


def zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def bundle_bytes(
    doc: dict[str, Any] | None = None, weights: dict[str, torch.Tensor] | None = None, extra: dict[str, bytes] | None = None
) -> bytes:
    """A bundle archive written by hand, so that tests can break any part of it."""
    members = {
        MANIFEST_NAME: json.dumps(doc if doc is not None else manifest_doc()).encode(),
        WEIGHTS_NAME: save_safetensors(weights if weights is not None else make_weights()),
    }
    members.update(extra or {})
    return zip_bytes(members)


def rejects(data: bytes, match: str, **expect: Any) -> None:
    with pytest.raises(BundleError, match=match):
        load_bundle_bytes(data, **expect)


# ---- round trip -----------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path: Path) -> None:
    manifest, weights = make_manifest(), make_weights()
    path = save_bundle(tmp_path / "models" / "dpm-v1.zip", manifest, weights)
    assert path == tmp_path / "models" / "dpm-v1.zip"
    loaded = load_bundle(path, expected_fingerprint=FINGERPRINT, expected_feature_spec=feature_spec())
    assert loaded.manifest == manifest
    assert loaded.manifest.ref == "dpm-v1@2"
    assert loaded.manifest.architecture["train_eps"] is True  # JSON keeps the bool a bool
    assert set(loaded.state_dict) == set(weights)
    for name, tensor in weights.items():
        assert torch.equal(loaded.state_dict[name], tensor), name
    # The weights load straight into a network of the recorded architecture.
    net = RouteQNetwork(QNetConfig.from_dict(loaded.manifest.architecture))
    net.load_state_dict(loaded.state_dict)
    assert loaded.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    with zipfile.ZipFile(path) as zf:
        assert sorted(zf.namelist()) == [MANIFEST_NAME, WEIGHTS_NAME]
    assert [p.name for p in path.parent.iterdir()] == ["dpm-v1.zip"]  # no temp file left behind


def test_generic_bundle_round_trip(tmp_path: Path) -> None:
    manifest = make_manifest(id="generic", version=1, kind="generic", attribute_vector=None, priorities=(),
                             reward_weights={"satisfaction": 0.0, "time": 0.7, "flow": 0.3})
    loaded = load_bundle(save_bundle(tmp_path / "generic.zip", manifest, make_weights()))
    assert loaded.manifest == manifest


def test_expected_tensors_match_the_network() -> None:
    expected = expected_tensors(ARCH.to_dict())
    assert expected == {name: (tuple(t.shape), t.dtype) for name, t in make_weights().items()}
    assert expected["node_encoder.weight"] == ((8, ARCH.node_features), torch.float32)


# ---- atomic save ----------------------------------------------------------------------------


def test_save_is_atomic_when_the_rename_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "dpm-v1.zip"
    save_bundle(target, make_manifest(), make_weights(seed=0))
    before = target.read_bytes()

    def failing_replace(src: Any, dst: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        save_bundle(target, make_manifest(version=3), make_weights(seed=1))
    assert target.read_bytes() == before  # the old bundle is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["dpm-v1.zip"]  # and the temp file is gone


def test_save_is_atomic_when_writing_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_fdopen = os.fdopen

    class BrokenFile:
        def __init__(self, fd: int) -> None:
            self._fh = real_fdopen(fd, "wb")

        def __enter__(self) -> "BrokenFile":
            return self

        def __exit__(self, *exc: object) -> None:
            self._fh.close()

        def write(self, data: bytes) -> int:
            self._fh.write(data[: len(data) // 2])  # half the archive reaches the disk, then it fails
            raise OSError("no space left on device")

    monkeypatch.setattr(os, "fdopen", lambda fd, mode: BrokenFile(fd))
    with pytest.raises(OSError, match="no space left"):
        save_bundle(tmp_path / "new.zip", make_manifest(), make_weights())
    assert list(tmp_path.iterdir()) == []


def test_save_refuses_a_bundle_the_loader_would_reject(tmp_path: Path) -> None:
    weights = make_weights()
    del weights["head.2.bias"]
    with pytest.raises(BundleError, match=r"missing \['head.2.bias'\]"):
        save_bundle(tmp_path / "broken.zip", make_manifest(), weights)
    assert list(tmp_path.iterdir()) == []


# ---- the archive ----------------------------------------------------------------------------


def test_rejects_a_file_that_is_not_a_zip() -> None:
    rejects(b"this is not an archive", r"bundle is not a zip archive \(expected manifest.json \+ weights.safetensors\)")


def test_rejects_an_extra_pickle_member() -> None:
    data = bundle_bytes(extra={"model.pkl": pickle.dumps({"weights": [1, 2, 3]})})
    rejects(data, r"unexpected members \['model.pkl'\]; only manifest.json and weights.safetensors are allowed")


def test_rejects_a_path_traversal_member() -> None:
    rejects(bundle_bytes(extra={"../../etc/evil.sh": b"#!/bin/sh\n"}), r"unexpected members \['../../etc/evil.sh'\]")


def test_rejects_a_duplicated_member() -> None:
    raw = bundle_bytes()
    buf = io.BytesIO(raw)
    with pytest.warns(UserWarning, match="Duplicate name"):
        with zipfile.ZipFile(buf, "a") as zf:
            zf.writestr(MANIFEST_NAME, json.dumps(manifest_doc(id="other")))
    rejects(buf.getvalue(), r"more than one member named \['manifest.json'\]")


@pytest.mark.parametrize("missing", [MANIFEST_NAME, WEIGHTS_NAME])
def test_rejects_a_missing_member(missing: str) -> None:
    members = {MANIFEST_NAME: json.dumps(manifest_doc()).encode(), WEIGHTS_NAME: save_safetensors(make_weights())}
    del members[missing]
    rejects(zip_bytes(members), f"bundle lacks {missing}")


def _patch_entry(data: bytes, name: str, *, central: tuple[int, bytes], local: tuple[int, bytes]) -> bytes:
    """Overwrite bytes of one member's central-directory record and local header (APPNOTE 4.3.7, 4.3.12)."""
    raw = bytearray(data)
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        info = zf.getinfo(name)
    start = 0
    while True:
        start = raw.index(b"PK\x01\x02", start)
        name_len = int.from_bytes(raw[start + 28 : start + 30], "little")
        if raw[start + 46 : start + 46 + name_len] == name.encode():
            break
        start += 4
    for base, (offset, value) in ((start, central), (info.header_offset, local)):
        raw[base + offset : base + offset + len(value)] = value
    return bytes(raw)


def test_rejects_a_member_whose_deflate_stream_is_corrupt() -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(MANIFEST_NAME, json.dumps(manifest_doc()))
        zf.writestr(WEIGHTS_NAME, save_safetensors(make_weights()))
    raw = bytearray(buf.getvalue())
    with zipfile.ZipFile(io.BytesIO(bytes(raw))) as zf:
        info = zf.getinfo(WEIGHTS_NAME)
    body = info.header_offset + 30 + len(info.filename) + len(info.extra)
    raw[body : body + 16] = b"\xff" * 16  # an invalid deflate block type: zlib.error, not a CRC mismatch
    rejects(bytes(raw), r"bundle archive is corrupt: weights.safetensors cannot be extracted \(error: .*\); re-download")


def test_rejects_an_encrypted_member() -> None:
    # General-purpose flag bit 0: central record offset 8, local header offset 6.
    data = _patch_entry(bundle_bytes(), MANIFEST_NAME, central=(8, b"\x01\x00"), local=(6, b"\x01\x00"))
    rejects(data, r"bundle member manifest.json is encrypted; .* write the archive unencrypted")


def test_rejects_an_unknown_compression_method() -> None:
    # Compression method: central record offset 10, local header offset 8; 99 is AES, which zipfile lacks.
    data = _patch_entry(bundle_bytes(), WEIGHTS_NAME, central=(10, b"\x63\x00"), local=(8, b"\x63\x00"))
    rejects(data, r"bundle member weights.safetensors uses zip compression method 99, which this node cannot read")


def test_rejects_an_oversized_member(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bundle_module, "MAX_MANIFEST_BYTES", 100)
    rejects(bundle_bytes(), r"manifest.json is \d+ bytes; the limit is 100")


def test_load_bundle_names_a_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(tmp_path / "nope.zip")
    with pytest.raises(BundleError, match="is a directory, not a bundle file"):
        load_bundle(tmp_path)


# ---- the manifest ---------------------------------------------------------------------------


def _without(key: str) -> dict[str, Any]:
    doc = manifest_doc()
    del doc[key]
    return doc


def _with(**values: Any) -> dict[str, Any]:
    doc = manifest_doc()
    doc.update(values)
    return doc


@pytest.mark.parametrize(
    ("make_doc", "message"),
    [
        (lambda: _with(model_class="torch.nn.Module"), r"manifest.json: model_class: Extra inputs are not permitted"),
        (lambda: _without("k"), r"manifest.json: k: Field required"),
        (lambda: _without("network_fingerprint"), r"manifest.json: network_fingerprint: Field required"),
        (lambda: _with(format_version=2), r"format_version 2 is not supported; this node reads version 1"),
        (lambda: _with(id="DPM V1!"), r"manifest.json: id: String should match pattern"),
        (lambda: _with(id="../escape"), r"manifest.json: id: String should match pattern"),
        (lambda: _with(version=0), r"manifest.json: version: Input should be greater than or equal to 1"),
        (lambda: _with(kind="ensemble"), r"manifest.json: kind: Input should be 'generic' or 'preference'"),
        (lambda: _with(k=0), r"manifest.json: k: Input should be greater than or equal to 1"),
        (lambda: _with(network_fingerprint="abc"), r"manifest.json: network_fingerprint: String should match pattern"),
        (lambda: _with(reward_weights={"satisfaction": 0.6, "time": 0.3}), r"manifest.json: reward_weights.flow: Field required"),
        (lambda: _with(training={**manifest_doc()["training"], "seed": "x"}), r"manifest.json: training.seed: Input should be a valid integer"),
        (lambda: [1, 2, 3], r"manifest.json: manifest: Input should be a valid dictionary"),
    ],
)
def test_rejects_a_bad_manifest(make_doc: Callable[[], Any], message: str) -> None:
    rejects(bundle_bytes(doc=make_doc()), message)


def test_rejects_a_manifest_that_is_not_json() -> None:
    data = zip_bytes({MANIFEST_NAME: b"{'id': 'single quotes'}", WEIGHTS_NAME: save_safetensors(make_weights())})
    rejects(data, r"manifest.json is not valid JSON")
    data = zip_bytes({MANIFEST_NAME: b"\xff\xfe\x00garbage", WEIGHTS_NAME: save_safetensors(make_weights())})
    rejects(data, r"manifest.json is not valid JSON")


def test_rejects_nan_in_the_manifest() -> None:
    doc = manifest_doc()
    doc["training"]["best_eval_reward"] = float("nan")  # json.dumps writes NaN, which Python's json reads back
    rejects(bundle_bytes(doc=doc), r"manifest.json: training.best_eval_reward: Input should be a finite number")


@pytest.mark.parametrize(
    ("architecture", "message"),
    [
        # QNetConfig.from_dict's message, which lists the keys the code knows, not a bare __init__ TypeError.
        ({**ARCH.to_dict(), "dropout": 0.1},
         r"architecture does not describe a RouteQNetwork: unknown Q-network config keys \['dropout'\]; known: \[.*'hidden_size'"),
        ({**ARCH.to_dict(), "hidden_size": 0}, r"architecture does not describe a RouteQNetwork: QNetConfig.hidden_size must be an integer from 1 to 1024"),
        # Refused before anything is built: 20,000 layers took 48 s of CPU on the meta device.
        ({**ARCH.to_dict(), "num_layers": 20_000}, r"QNetConfig.num_layers must be an integer from 1 to 16, got 20000"),
    ],
)
def test_rejects_an_architecture_the_code_cannot_build(architecture: dict[str, Any], message: str) -> None:
    rejects(bundle_bytes(doc=manifest_doc(architecture=architecture)), message)


def test_a_huge_claimed_architecture_is_refused_by_its_caps() -> None:
    # 10^6 hidden units would need terabytes as real tensors, and minutes to build even on the meta device.
    doc = manifest_doc(architecture={**ARCH.to_dict(), "hidden_size": 1_000_000, "head_hidden": 1_000_000})
    rejects(bundle_bytes(doc=doc), r"QNetConfig.hidden_size must be an integer from 1 to 1024, got 1000000")


# ---- the weights ----------------------------------------------------------------------------


def test_rejects_weights_that_are_not_safetensors() -> None:
    data = zip_bytes({MANIFEST_NAME: json.dumps(manifest_doc()).encode(), WEIGHTS_NAME: b"\x00\x01 random bytes"})
    rejects(data, r"weights.safetensors is not valid safetensors")


def test_rejects_pickle_bytes_as_weights() -> None:
    data = zip_bytes({MANIFEST_NAME: json.dumps(manifest_doc()).encode(), WEIGHTS_NAME: pickle.dumps(make_weights())})
    rejects(data, r"weights.safetensors looks like a pickle; only safetensors weights are accepted")


def test_rejects_a_torch_save_archive_as_weights() -> None:
    buf = io.BytesIO()
    torch.save(make_weights(), buf)
    data = zip_bytes({MANIFEST_NAME: json.dumps(manifest_doc()).encode(), WEIGHTS_NAME: buf.getvalue()})
    rejects(data, r"weights.safetensors looks like a torch.save archive \(pickle inside\)")


def test_rejects_a_missing_tensor() -> None:
    weights = make_weights()
    del weights["head.2.bias"]
    rejects(bundle_bytes(weights=weights), r"weights do not match the architecture: missing \['head.2.bias'\], unexpected \[\]")


def test_rejects_an_unexpected_tensor() -> None:
    weights = {**make_weights(), "backdoor.weight": torch.zeros(3)}
    rejects(bundle_bytes(weights=weights), r"missing \[\], unexpected \['backdoor.weight'\]")


def test_rejects_a_wrong_shape() -> None:
    weights = make_weights()
    weights["head.2.weight"] = torch.zeros((1, 9))
    rejects(bundle_bytes(weights=weights), r"tensor head.2.weight has shape \(1, 9\); the architecture needs \(1, 8\)")


def test_rejects_a_wrong_dtype() -> None:
    weights = make_weights()
    weights["head.2.weight"] = weights["head.2.weight"].double()
    rejects(bundle_bytes(weights=weights), r"tensor head.2.weight has dtype torch.float64; the architecture needs torch.float32")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_rejects_non_finite_values(bad: float) -> None:
    weights = make_weights()
    weights["path_encoder.bias"] = weights["path_encoder.bias"].clone()
    weights["path_encoder.bias"][3] = bad
    rejects(bundle_bytes(weights=weights), r"tensor path_encoder.bias holds NaN or infinite values")


# ---- compatibility with this node -----------------------------------------------------------


def test_rejects_a_foreign_fingerprint() -> None:
    rejects(bundle_bytes(), r"bundle dpm-v1@2 was trained on network abababababab…, but this node runs cdcdcdcdcdcd…; retrain",
            expected_fingerprint=OTHER_FINGERPRINT)
    assert load_bundle_bytes(bundle_bytes(), expected_fingerprint=FINGERPRINT).manifest.network_fingerprint == FINGERPRINT


def test_rejects_a_feature_spec_mismatch() -> None:
    other_version = {**feature_spec(), "version": 99}
    rejects(bundle_bytes(), rf"feature spec version {FEATURE_SPEC_VERSION}; this node computes 99 \(differing entries: version\)",
            expected_feature_spec=other_version)
    # Same version number, different content: the message still names what differs.
    other_threshold = {**feature_spec(), "traffic_high_occupancy": 0.5}
    rejects(bundle_bytes(), r"differing entries: traffic_high_occupancy\)", expected_feature_spec=other_threshold)


def test_a_bundle_of_an_older_feature_spec_is_told_to_retrain_not_shown_a_shape_error() -> None:
    # A spec-2 bundle: no candidate features, so its head is 3 columns narrower than this code's.
    old_spec = {key: value for key, value in feature_spec().items() if key != "candidate"} | {"version": 2}
    old_arch = {key: value for key, value in ARCH.to_dict().items() if key not in ("candidate_features", "q_adds_immediate_reward")}
    old_weights = RouteQNetwork(QNetConfig(**old_arch, candidate_features=0, q_adds_immediate_reward=False)).state_dict()
    doc = manifest_doc(architecture=old_arch, feature_spec=old_spec)
    rejects(bundle_bytes(doc=doc, weights=old_weights), r"shape", expected_fingerprint=FINGERPRINT)
    rejects(bundle_bytes(doc=doc, weights=old_weights),
            rf"feature spec version 2; this node computes {FEATURE_SPEC_VERSION} \(differing entries: candidate, version\); retrain",
            expected_feature_spec=feature_spec())


def test_rejects_a_preference_bundle_without_attribute_vector() -> None:
    rejects(bundle_bytes(doc=manifest_doc(attribute_vector=None, priorities=())), r"preference bundle dpm-v1@2 has no attribute_vector")
    rejects(bundle_bytes(doc=manifest_doc(attribute_vector={}, priorities=())), r"preference bundle dpm-v1@2 has no attribute_vector")


def test_rejects_a_bad_attribute_vector() -> None:
    bad_value = {"road_type": "zigzag", "lanes": "two", "complexity": "simple", "traffic": "low"}
    rejects(bundle_bytes(doc=manifest_doc(attribute_vector=bad_value)),
            r"dpm-v1@2 attribute_vector/priorities: road_type must be one of straight, curved; got 'zigzag'")
    rejects(bundle_bytes(doc=manifest_doc(priorities=("speed",))),
            r"attribute_vector/priorities: unknown priority 'speed'")
    rejects(bundle_bytes(doc=manifest_doc(attribute_vector={"road_type": "straight"})),
            r"attribute_vector/priorities: preference vector lacks lanes, complexity, traffic")


def test_rejects_reward_weights_not_summing_to_one() -> None:
    doc = manifest_doc(reward_weights={"satisfaction": 0.6, "time": 0.3, "flow": 0.3})
    rejects(bundle_bytes(doc=doc), r"bundle dpm-v1@2 reward weights do not sum to 1")
    # The message is RewardWeights' own, which says what to do.
    rejects(bundle_bytes(doc=doc), r"= 1.2\d*; divide each by 1.2")
    zero = manifest_doc(reward_weights={"satisfaction": 0.0, "time": 0.0, "flow": 0.0})
    rejects(bundle_bytes(doc=zero), r"bundle dpm-v1@2 reward weights are all 0; at least one reward weight must be positive")


def test_every_bundle_error_is_a_user_facing_error() -> None:
    with pytest.raises(EdgerouteError):
        load_bundle_bytes(b"not a zip")


def test_weights_whose_header_length_starts_with_0x80_are_not_taken_for_pickle(tmp_path: Path) -> None:
    # hidden 32 / 1 layer gives a safetensors header whose length has 0x80 as its first byte.
    from models.qnet import QNetConfig, RouteQNetwork
    from safetensors.torch import save

    config = QNetConfig(hidden_size=32, head_hidden=32, num_layers=1)
    model = RouteQNetwork(config)
    raw = save({k: v.contiguous() for k, v in model.state_dict().items()})
    assert raw[:1] == b"\x80" and raw[8:9] == b"{"
    manifest = make_manifest(architecture=config.to_dict())
    path = save_bundle(tmp_path / "m.bundle", manifest, model.state_dict())
    loaded = load_bundle(path)
    assert set(loaded.state_dict) == set(model.state_dict())


def _with_sizes(archive: bytes, name: str, size: int) -> bytes:
    """The archive with ``name``'s uncompressed size rewritten to ``size`` in both headers (a bomb's lie)."""
    data = bytearray(archive)
    encoded = name.encode()
    # Central directory entries hold the uncompressed size at offset 24 and the name at 46; local
    # headers hold it at 22 and the name at 30.
    pos = 0
    while (pos := data.find(b"PK\x01\x02", pos)) >= 0:
        if data[pos + 46 : pos + 46 + len(encoded)] == encoded:
            data[pos + 24 : pos + 28] = size.to_bytes(4, "little")
        pos += 4
    pos = 0
    while (pos := data.find(b"PK\x03\x04", pos)) >= 0:
        if data[pos + 30 : pos + 30 + len(encoded)] == encoded:
            data[pos + 22 : pos + 26] = size.to_bytes(4, "little")
        pos += 4
    return bytes(data)


def test_a_member_that_understates_its_size_is_cut_off_at_the_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    # Deflate bomb: 8 MB of zeros in a few kilobytes, claiming 100 bytes. The reader stops at the
    # limit (or at the claimed size, where the CRC then fails) instead of inflating it all.
    monkeypatch.setattr(bundle_module, "MAX_MANIFEST_BYTES", 1 << 20)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(MANIFEST_NAME, b"0" * (8 << 20))
        zf.writestr(WEIGHTS_NAME, save_safetensors(make_weights()))
    rejects(_with_sizes(buf.getvalue(), MANIFEST_NAME, 100), r"manifest.json (decompresses to more than|cannot be extracted)")
    honest = buf.getvalue()
    rejects(honest, r"manifest.json is 8388608 bytes; the limit is 1048576")


@pytest.mark.parametrize("method", [zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA])
def test_bzip2_and_lzma_members_are_refused_before_decompression(method: int) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=method) as zf:
        zf.writestr(MANIFEST_NAME, json.dumps(manifest_doc()).encode())
        zf.writestr(WEIGHTS_NAME, save_safetensors(make_weights()))
    rejects(buf.getvalue(), rf"uses zip compression method {method}, which this node cannot read; write the archive with deflate")


def test_a_deeply_nested_manifest_is_a_bundle_error() -> None:
    nested = b"[" * 100_000 + b"]" * 100_000
    rejects(zip_bytes({MANIFEST_NAME: nested, WEIGHTS_NAME: save_safetensors(make_weights())}), r"manifest.json nests too deeply")
