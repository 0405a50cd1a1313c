"""Range checks shared by the hyperparameter dataclasses' ``__post_init__``."""

from __future__ import annotations

import math
from collections.abc import Callable


def check_numbers(owner: str, config: object, checks: tuple[tuple[str, Callable[[float], bool], str], ...]) -> None:
    """Raise ValueError naming ``owner.field`` unless each field is a finite number passing its check.

    A bool is refused (it is an int to Python), and so is NaN, which passes every comparison as
    False and would otherwise slip through a check written as ``not value <= 0``.
    """
    for name, ok, what in checks:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not ok(value):
            raise ValueError(f"{owner}.{name} must be a finite number {what}, got {value!r}")
