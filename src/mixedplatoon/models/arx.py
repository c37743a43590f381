"""The human-driver model's fixed part: transfer function with delay (eq. 1) and its ARX (eq. 2).

The ARX convention is the paper's::

    v[k] = -sum_{i=1..4} c_i v[k-i] + sum_{i=1..4} b_i u[k-i]

with ``v`` the HV velocity and ``u`` the velocity of the AV it follows (both m/s).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mixedplatoon.core.artifacts import ArtifactError, read_json

# python-control is imported where it is used: loading it (and scipy.signal with it) takes
# about a second, which every job that only runs an ARX (the Monte Carlo's batches, the
# evaluations) would pay.
if TYPE_CHECKING:
    import control

ARX_ORDER = 4
PADE_ORDER = 2


@dataclasses.dataclass(frozen=True)
class TransferFunction:
    """Eq. (1): ``K (1 + Tz s) / (1 + 2 gamma Tw s + Tw^2 s^2) exp(-Td s)``; times in seconds."""

    K: float
    Tz: float
    Tw: float
    gamma: float
    Td: float

    def as_array(self) -> np.ndarray:
        return np.array([self.K, self.Tz, self.Tw, self.gamma, self.Td], dtype=np.float64)

    @classmethod
    def from_array(cls, values) -> TransferFunction:
        return cls(*(float(v) for v in values))

    @classmethod
    def from_mapping(cls, mapping) -> TransferFunction:
        return cls(*(float(mapping[f.name]) for f in dataclasses.fields(cls)))

    def rational_part(self) -> control.TransferFunction:
        """The delay-free factor ``K (1 + Tz s) / (1 + 2 gamma Tw s + Tw^2 s^2)``."""
        import control

        return control.tf(
            [self.K * self.Tz, self.K], [self.Tw**2, 2.0 * self.gamma * self.Tw, 1.0]
        )

    def rational_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator of :meth:`rational_part`, highest power of s first, as
        python-control holds them (leading zeros dropped; a zero numerator over 1), without
        building the object: the fit evaluates the response hundreds of times."""
        num = np.trim_zeros(np.array([self.K * self.Tz, self.K]), "f")
        den = np.trim_zeros(np.array([self.Tw**2, 2.0 * self.gamma * self.Tw, 1.0]), "f")
        if num.size == 0:
            return np.zeros(1), np.ones(1)
        return num, den


@dataclasses.dataclass(frozen=True)
class ArxModel:
    """Eq. (2) at sample time ``dt_s``: auto-regressive ``c`` and exogenous ``b``, 4 each."""

    dt_s: float
    c: tuple[float, ...]
    b: tuple[float, ...]

    def to_json(self) -> dict:
        return {"dt": self.dt_s, "c": list(self.c), "b": list(self.b)}

    @classmethod
    def from_json(cls, obj: dict) -> ArxModel:
        c, b = tuple(float(x) for x in obj["c"]), tuple(float(x) for x in obj["b"])
        if len(c) != ARX_ORDER or len(b) != ARX_ORDER:
            raise ValueError(f"ARX model: expected {ARX_ORDER} c and b coefficients, got {obj}")
        return cls(float(obj["dt"]), c, b)

    @classmethod
    def read(cls, path: str | Path) -> ArxModel:
        """The model of an ``arx.json``; an unreadable or incomplete file is a ValueError
        naming it."""
        record = read_json(path, "ARX model", "the identify stage", ("dt", "c", "b"))
        try:
            return cls.from_json(record)
        except (ValueError, TypeError) as err:
            raise ArtifactError(f"{path}: not a readable ARX model ({type(err).__name__}: "
                                f"{err}); rerun the identify stage") from None


def rounded(model: ArxModel, decimals: int | None) -> ArxModel:
    """``model`` with its coefficients rounded to ``decimals`` (None: unchanged); the
    published code hard-codes 4-decimal values (config ``control.arx_round_decimals``)."""
    if decimals is None:
        return model
    return ArxModel(model.dt_s, tuple(round(x, decimals) for x in model.c),
                    tuple(round(x, decimals) for x in model.b))


def discretise(tf: TransferFunction, dt_s: float) -> ArxModel:
    """Second-order Pade of the delay times the rational part, zero-order hold at ``dt_s``.

    The product is strictly proper of order 4, so its ZOH discretisation is
    ``(b1 z^3 + ... + b4) / (z^4 + c1 z^3 + ... + c4)``, which is eq. (2).
    """
    import control

    pade_num, pade_den = control.pade(tf.Td, PADE_ORDER)
    continuous = control.tf(pade_num, pade_den) * tf.rational_part()
    discrete = control.c2d(continuous, dt_s, method="zoh")
    num = np.atleast_1d(np.squeeze(discrete.num[0][0])).astype(np.float64)
    den = np.atleast_1d(np.squeeze(discrete.den[0][0])).astype(np.float64)
    num, den = num / den[0], den / den[0]
    order = len(den) - 1
    if order > ARX_ORDER or len(num) > order:
        raise ValueError(f"discretised model is not of ARX order {ARX_ORDER}: num {num}, den {den}")
    # Align b with c (b_i multiplies u[k-i]); a lower-order product (Td = 0 makes the Pade
    # factor 1) is the same model with trailing zero coefficients.
    num = np.concatenate([np.zeros(order - len(num)), num, np.zeros(ARX_ORDER - order)])
    den = np.concatenate([den, np.zeros(ARX_ORDER - order)])
    return ArxModel(float(dt_s), tuple(den[1:].tolist()), tuple(num.tolist()))


def free_run(model: ArxModel, u_mps: np.ndarray, held_outputs: int = 0) -> np.ndarray:
    """ARX velocity driven by ``u_mps``.

    With ``held_outputs = 0``, from a zero history (v and u zero before sample 0). Otherwise
    the first ``held_outputs`` outputs are zero and the recursion (:func:`step`) starts at that
    sample from those zeros and the measured inputs before it (the authors' scripts, with
    ``held_outputs = 4``); both agree when the inputs before that sample are zero.
    """
    if held_outputs == 0:
        return _zero_history_run(model, u_mps)
    if held_outputs < ARX_ORDER:
        raise ValueError(f"held_outputs = {held_outputs}: expected 0 or at least {ARX_ORDER}")
    u = np.asarray(u_mps, dtype=np.float64)
    v = np.zeros_like(u)
    for k in range(held_outputs, len(u)):
        v[k] = step(model, v[k - ARX_ORDER:k][::-1], u[k - ARX_ORDER:k][::-1])
    return v


def _zero_history_run(model: ArxModel, u_mps) -> np.ndarray:
    """The ARX from a zero history: ``scipy.signal.lfilter([0, b1..b4], [1, c1..c4], u)``,
    computed by the same direct-form-II-transposed recursion, operation for operation, so the
    result is lfilter's to the last bit, without loading scipy.signal (about a second)."""
    _, a1, a2, a3, a4 = (1.0, *model.c)
    b0, b1, b2, b3, b4 = (0.0, *model.b)
    z0 = z1 = z2 = z3 = 0.0
    u = np.asarray(u_mps, dtype=np.float64)
    v = np.empty(u.shape)
    for k, x in enumerate(u.tolist()):
        y = z0 + b0 * x
        z0 = z1 + x * b1 - y * a1
        z1 = z2 + x * b2 - y * a2
        z2 = z3 + x * b3 - y * a3
        z3 = x * b4 - y * a4
        v[k] = y
    return v


def step(model: ArxModel, v_hist_mps: np.ndarray, u_hist_mps: np.ndarray) -> float:
    """One ARX step from the last four HV and AV velocities, most recent first."""
    return float(-np.dot(model.c, v_hist_mps) + np.dot(model.b, u_hist_mps))


def rmse(prediction: np.ndarray, measured: np.ndarray) -> float:
    """Eq. (8): root mean square error over all samples."""
    return float(np.sqrt(np.mean((np.asarray(prediction) - np.asarray(measured)) ** 2)))
