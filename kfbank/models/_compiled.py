"""The models' compiled kernels behind one signature, for the fused pipeline loop.

A model that has them returns its tables from ``compiled(dt)``: a named tuple whose class
selects the kernels at compile time (numba ``overload``; cacheable, unlike passing jitted
functions as arguments). The kernels are the same ones the model's ``predict`` and ``h``
call, so the fused loop and the model compute the same bits.

- ``predict_into(tb, x, u, p, dt, out, scratch)``: out (M, n) = state after dt from x with
  u held (scratch: the model's work space, from ``scratch_for(tb)``);
- ``h_pre_into(tb, x, u, p, out)``: out (M, m) = the outputs before the parameters only the
  outputs see (sensor biases); it reads only the parameters the prediction reads, so rows
  of one dynamics class (``_protocol``) at the same state have the same bits here;
- ``h_post_into(tb, pre, p, out)``: out (M, m) = measured outputs from those: h_pre_into
  then h_post_into computes the bits of the model's ``h``;
- ``op_into(tb, x, u, out)``: out (M,) = operating point (the gain schedule's variable);
  for an unscheduled model it is never called.
"""
from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba.extending import overload

from . import _linear as _lin
from . import _tf_kernels as _tf

__all__ = ["LinearTables", "TurbofanTables", "h_post_into", "h_pre_into", "op_into", "predict_into",
           "scratch_for"]

TurbofanTables = namedtuple("TurbofanTables", "tau ref smin smax knots dk flat dflat")
LinearTables = namedtuple("LinearTables", "Ad Bd Gd C D Gy nu n")


def _cls(tb):
    return getattr(tb, "instance_class", None)


def predict_into(tb, x, u, p, dt, out, scratch):  # pragma: no cover - compiled only
    raise NotImplementedError("compiled kernels only")


def scratch_for(tb):  # pragma: no cover - compiled only
    raise NotImplementedError("compiled kernels only")


def h_pre_into(tb, x, u, p, out):  # pragma: no cover - compiled only
    raise NotImplementedError("compiled kernels only")


def h_post_into(tb, pre, p, out):  # pragma: no cover - compiled only
    raise NotImplementedError("compiled kernels only")


def op_into(tb, x, u, out):  # pragma: no cover - compiled only
    raise NotImplementedError("compiled kernels only")


@overload(scratch_for)
def _scratch_ov(tb):
    if _cls(tb) is TurbofanTables:
        return lambda tb: np.empty((6, _tf.LANES, 5))
    if _cls(tb) is LinearTables:
        return lambda tb: np.empty((1, 1))


@overload(predict_into)
def _predict_ov(tb, x, u, p, dt, out, scratch):
    if _cls(tb) is TurbofanTables:
        return lambda tb, x, u, p, dt, out, scratch: _tf.predict_tb(x, u, p, dt, tb, out, scratch)
    if _cls(tb) is LinearTables:
        return lambda tb, x, u, p, dt, out, scratch: _lin.predict_tb(x, u, p, dt, tb, out)


@overload(h_pre_into)
def _h_pre_ov(tb, x, u, p, out):
    if _cls(tb) is TurbofanTables:
        return lambda tb, x, u, p, out: _tf.h_pre_tb(x, u, p, tb, out)
    if _cls(tb) is LinearTables:
        return lambda tb, x, u, p, out: _lin.h_pre_tb(x, u, p, tb, out)


@overload(h_post_into)
def _h_post_ov(tb, pre, p, out):
    if _cls(tb) is TurbofanTables:
        return lambda tb, pre, p, out: _tf.h_post_tb(pre, p, tb, out)
    if _cls(tb) is LinearTables:
        return lambda tb, pre, p, out: _lin.h_post_tb(pre, p, tb, out)


@overload(op_into)
def _op_ov(tb, x, u, out):
    if _cls(tb) is TurbofanTables:
        return lambda tb, x, u, out: _tf.op_tb(x, u, tb, out)
    if _cls(tb) is LinearTables:
        def _none(tb, x, u, out):
            out[:] = 0.0
        return _none
