"""The one validator for the fixed-shape float arrays that typed values hold (observations, states, commands)."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.common.errors import ValidationError


def frozen_array(
    name: str, value: Any, shape: tuple[int, ...], *, finite: bool = True, flatten: bool = False
) -> np.ndarray:
    """Return ``value`` as a read-only float32 copy of exactly ``shape``, or raise ``ValidationError``.

    Args:
        name: the field, named in the error.
        value: an array or nested sequence of real numbers (bool, string and object dtypes are refused).
        shape: the shape it must have.
        finite: refuse NaN and Inf.
        flatten: accept any shape with the right number of elements (e.g. ``[1, 63]`` for ``[63]``).
    """
    if isinstance(value, np.ndarray) and value.dtype == np.float32 and value.shape == shape:
        arr = value.copy()  # the common case, e.g. on the control loop every tick
    else:
        arr = np.asarray(value)
        if flatten:
            arr = arr.reshape(-1)
        if arr.shape != shape:
            raise ValidationError(name, f"expected shape {list(shape)}, got {list(arr.shape)}")
        if arr.dtype.kind not in "fiu":
            raise ValidationError(name, f"expected a real-valued array, got dtype {arr.dtype}")
        arr = arr.astype(np.float32)
    if finite and not np.isfinite(arr).all():
        raise ValidationError(name, "contains NaN or Inf")
    arr.flags.writeable = False
    return arr
