"""Reading a /metrics body back through prometheus-client's own parser."""

from __future__ import annotations

from prometheus_client.parser import text_string_to_metric_families


def metric_samples(text: str, name: str, **labels: str) -> dict[str, float]:
    """Worker -> value of each sample called ``name`` whose labels besides ``worker`` are exactly ``labels``."""
    found: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name != name:
                continue
            others = {k: v for k, v in sample.labels.items() if k != "worker"}
            if others == labels:
                worker = sample.labels.get("worker", "")
                assert worker.isdigit(), f"{name}{labels} has no worker label: {sample}"
                assert worker not in found, f"two samples of {name}{labels} for worker {worker}"
                found[worker] = sample.value
    return found


def metric_sample(text: str, name: str, **labels: str) -> float:
    """The value of the one sample of ``name`` with these labels (besides ``worker``) in a /metrics body."""
    values = metric_samples(text, name, **labels)
    assert len(values) == 1, f"{len(values)} samples of {name}{labels} in:\n{text}"
    return next(iter(values.values()))
