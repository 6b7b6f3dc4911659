"""The two Hall decoders behind one compiled entry point, and their wrappers for callers that
hold arrays (the controller compiles its own calls to ``decode``).

``QuadratureDecoder`` is the better decoder (``quadrature``), ``PaperDecoder`` the paper's
(``paper``); both keep their state in one float array and run on packed terms built from a
calibration record's ``DecoderParams``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from positioner.stage.packing import borrowed

from .common import (
    OUT_SIZE,
    PAPER,
    QUADRATURE,
    SINGULAR,
    STATE_SIZE,
    DecodedPose,
    DecoderTerms,
    Normaliser,
    decoder_terms,
    readings,
    unpack_decoder,
)
from .paper import decode_paper, pair_inputs, reset_paper, tracked_angles
from .params import DecoderParams
from .quadrature import decode_quadrature, reset_quadrature


@njit(cache=True, error_model="numpy")
def decode(t: DecoderTerms, st: np.ndarray, hall: np.ndarray, laser: np.ndarray,
           out: np.ndarray) -> int:
    """One sample through the decoder the terms name; returns common.OK or SINGULAR."""
    if t.kind == QUADRATURE:
        return decode_quadrature(t, st, hall, laser, out)
    return decode_paper(t, st, hall, laser, out)


@njit(cache=True, error_model="numpy")
def reset(t: DecoderTerms, st: np.ndarray, pose: np.ndarray) -> None:
    if t.kind == QUADRATURE:
        reset_quadrature(st, pose)
    else:
        reset_paper(t, st, pose)


@njit(cache=True, error_model="numpy")
def _decode_packed(buf: np.ndarray, index: np.ndarray, st: np.ndarray, hall: np.ndarray,
                   laser: np.ndarray, out: np.ndarray) -> int:
    b = borrowed  # every argument outlives the call
    return decode(unpack_decoder(b(buf), b(index)), b(st), b(hall), b(laser), b(out))


@njit(cache=True, error_model="numpy")
def _reset_packed(buf: np.ndarray, index: np.ndarray, st: np.ndarray,
                  pose: np.ndarray) -> None:
    reset(unpack_decoder(buf, index), st, pose)


@njit(cache=True, error_model="numpy")
def _pair_inputs_packed(buf: np.ndarray, index: np.ndarray, st: np.ndarray, n: np.ndarray,
                        psi: float, wx: np.ndarray, wy: np.ndarray, sc: np.ndarray) -> None:
    pair_inputs(unpack_decoder(buf, index), n, psi, st[12:14], wx, wy, sc)


@njit(cache=True, error_model="numpy")
def _tracked_angles_packed(buf: np.ndarray, index: np.ndarray, xyp: np.ndarray,
                           out: np.ndarray) -> None:
    t = unpack_decoder(buf, index)
    for i in range(xyp.shape[0]):
        tracked_angles(t, xyp[i, 0], xyp[i, 1], xyp[i, 2], out[i])


class _Decoder:
    name = ""

    def __init__(self, params: DecoderParams, start_pose: np.ndarray | None = None,
                 iterations: int = 1) -> None:
        self.p = params
        self.buf, self.index = decoder_terms(params, self.name, iterations)
        self.norm = Normaliser(params)
        self.state = np.zeros(STATE_SIZE)
        self._out = np.empty(OUT_SIZE)
        self.reset(np.zeros(6) if start_pose is None else start_pose)

    @property
    def pose(self) -> np.ndarray:
        return self.state[0:6].copy()

    def reset(self, pose: np.ndarray) -> None:
        """Start tracking from a known pose (homing): the pitch count is not observable."""
        _reset_packed(self.buf, self.index, self.state, np.asarray(pose, dtype=float))

    def decode(self, hall_v: np.ndarray, laser_m: np.ndarray) -> DecodedPose:
        hall, laser = readings(hall_v, laser_m)
        if _decode_packed(self.buf, self.index, self.state, hall, laser,
                          self._out) == SINGULAR:
            raise np.linalg.LinAlgError(f"{self.name} decoder: singular system")
        o = self._out
        return DecodedPose(o[0:6].copy(), int(o[6]), int(o[7]), int(o[8]), int(o[9]),
                           float(o[10]))


class QuadratureDecoder(_Decoder):
    """All six channels fitted through the field model with its harmonics."""

    name = "quadrature"


class PaperDecoder(_Decoder):
    """Section III's decoder: eight sections, sensor switching, eqs. 6-8."""

    name = "paper"

    def pair_inputs(self, n: np.ndarray, psi: float) -> tuple[
            np.ndarray, np.ndarray, list[tuple[float, float]]]:
        """``paper.pair_inputs`` on this decoder's terms: the readings in matrix axes (wx,
        wy per sensor) and each pair's (s, c)."""
        wx, wy, sc = np.empty(3), np.empty(3), np.empty(4)
        _pair_inputs_packed(self.buf, self.index, self.state, np.asarray(n, dtype=float),
                            float(psi), wx, wy, sc)
        return wx, wy, [(float(sc[0]), float(sc[1])), (float(sc[2]), float(sc[3]))]

    def tracked_angles(self, xyp: np.ndarray) -> np.ndarray:
        """``paper.tracked_angles`` at N known poses, xyp (N, 3) of x, y, psi: (N, 4) of x of
        A, y of A, y of B, x of C (the pairs' angles first)."""
        xyp = np.ascontiguousarray(xyp, dtype=float)
        out = np.empty((xyp.shape[0], 4))
        _tracked_angles_packed(self.buf, self.index, xyp, out)
        return out


DECODERS: dict[str, type[_Decoder]] = {"quadrature": QuadratureDecoder, "paper": PaperDecoder}
__all__ = ["DECODERS", "PAPER", "QUADRATURE", "PaperDecoder", "QuadratureDecoder", "decode",
           "reset"]
