"""One-query prediction with as little per-call Python and NumPy work as possible.

:class:`~moe.networks.FrozenMLP` evaluates a batch: per layer one matmul, one bias add and one
LeakyReLU, each a NumPy call that allocates. For a single query these fixed per-call costs
(~0.1-0.5 us each) dominate: the pendulum MoE's arithmetic is a few thousand flops. The
closures built here cut the calls to a minimum, from the same folded float64 layers (input
and output standardisation already inside the first and last layers) the batch path uses, so
they agree with ``predict`` up to floating-point rounding:

- the first layers of all networks (the classifier and every regressor of a MoE) are stacked
  into one matrix, and the query is copied into a buffer ``x = [p, 1]`` whose 1 carries the
  biases: one ``dot`` gives every first-layer pre-activation;
- a hidden layer's units appear twice, once scaled by the LeakyReLU slope ``s``: with
  ``a = x W + b`` the activation ``max(a, s a)`` is one ``maximum`` of the two halves of a
  buffer (``s`` in (0, 1)). Only for small layers (at most ``DOUBLE_UP_TO`` weights, e.g. the
  pendulum's stacked 3 x ~115): a larger doubled ``dot`` costs more than the ``multiply``
  (``s a``) it saves;
- a constant unit (weight 0, bias 1, so its activation is 1) ends every hidden block, and the
  next layer's bias is the weight row of that unit: later layers, the logits and the outputs
  need one ``dot`` each, no bias ``add``;
- a network without hidden layers gets one of width ``2 d`` computing ``leaky(x)`` and
  ``leaky(-x)``, whose difference is ``(1 + s) x``, so every network has a hidden layer;
- products with few outputs from many inputs (the vehicle gate's 501 -> 6 logits) are taken
  as ``W.T @ h``, 2-3x faster in OpenBLAS than ``h @ W``;
- the buffers are preallocated and written with ``out=`` arguments; the products are bound
  ``ndarray.dot`` methods (``np.dot``'s ``__array_function__`` dispatch costs ~0.1 us); all
  arrays, views and functions are closure cells (no attribute or global look-ups).

A pendulum MoE query is thus one copy and five NumPy calls (first ``dot``, ``maximum``, logits
``dot``, ``argmax``, the chosen expert's ``dot``); a deeper network adds one ``dot`` and one
``maximum`` (plus a ``multiply`` if not doubled) per extra hidden layer. A MoE that predicts with
its blend (``build_predictor(..., blend=T)``, the coupled MoE) runs every expert and sums their
outputs weighted by ``softmax(logits / T)``.

This state is derived from the fitted networks whenever they are set (``fit``, ``load``,
unpickling, copying); it is never saved. The preallocated buffers make a closure unsafe to call
from two threads at once: ``predict_one`` serialises its calls with a lock, and every
``fast_predictor()`` returns an unchecked closure with its own buffers (use one per thread).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from moe.errors import MoEError
from moe.networks import LEAKY_SLOPE, FrozenMLP

#: A one-query predictor: ``p`` of shape ``(n_features,)`` -> a new ``(n_outputs,)`` array.
Predictor = Callable[[Any], np.ndarray]

#: A hidden layer's units are doubled (see above) while its weight matrix has at most this
#: many entries: a larger doubled ``dot`` costs more than the ``multiply`` it saves (measured:
#: the vehicle MoE's stacked 5 x ~1000 first layer and the vehicle SNN's 201 x 200 layer are
#: faster with ``multiply`` + ``maximum``; the pendulum MoE's 3 x ~115 and SNN's 3 x 301
#: faster doubled).
DOUBLE_UP_TO = 2048

_Layer = tuple[np.ndarray, np.ndarray]  # folded (weights (n_in, n_out), bias (n_out,))


def _with_hidden(layers: Sequence[_Layer]) -> list[_Layer]:
    """The layers, with a hidden layer ``x -> (x, -x)`` put first if there is none.

    ``leaky(v) - leaky(-v) == (1 + s) v``, so the output layer ``y = x W + b`` becomes
    ``y = [leaky(x), leaky(-x)] [W; -W] / (1 + s) + b``.
    """
    if len(layers) > 1:
        return list(layers)
    (w, b), d = layers[0], layers[0][0].shape[0]
    eye = np.eye(d)
    return [(np.hstack([eye, -eye]), np.zeros(2 * d)), (np.vstack([w, -w]) / (1 + LEAKY_SLOPE), b)]


def _doubled(a: np.ndarray) -> np.ndarray:
    """``[a, s a]`` along the last axis, C-contiguous float64."""
    return np.ascontiguousarray(np.concatenate([a, LEAKY_SLOPE * a], axis=-1), dtype=np.float64)


def _hidden_step(w: np.ndarray, b: np.ndarray, src: np.ndarray, double: bool | None) -> tuple:
    """A hidden layer after the first one, reading ``src`` (previous activations + a 1).

    Returns ``(left, right, pre, pre_a, pre_b, act, single)``: ``dot(left, right, pre)`` (the
    product ``src @ W``, see :func:`_oriented`), with ``single`` then
    ``multiply(pre, s, out=pre_b)``, then ``maximum(pre_a, pre_b, out=act)`` leaves the
    activations plus a trailing 1 in ``act``.
    """
    n_in, n_out = w.shape
    a = np.zeros((n_in + 1, n_out + 1))
    a[:n_in, :n_out] = w
    a[n_in, :n_out] = b
    a[n_in, n_out] = 1.0  # the constant unit stays 1 (and max(1, s) = 1)
    if double is None:
        double = a.size <= DOUBLE_UP_TO
    if double:
        pre = np.empty(2 * (n_out + 1))
        pre_a, pre_b = pre[: n_out + 1], pre[n_out + 1 :]
        return (*_oriented(src, _doubled(a)), pre, pre_a, pre_b, np.empty(n_out + 1), False)
    pre = np.empty(n_out + 1)
    a = np.ascontiguousarray(a)
    return (*_oriented(src, a), pre, pre, np.empty(n_out + 1), np.empty(n_out + 1), True)


def _output_matrix(w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The output layer with its bias as the weight row of the constant unit."""
    return np.ascontiguousarray(np.vstack([w, b[None, :]]), dtype=np.float64)


def _oriented(src: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(left, right)`` with ``dot(left, right) == src @ w``.

    For few outputs from many inputs (the vehicle classifier's 501 -> 6 logits), OpenBLAS is
    2-3x faster on the transposed product ``w.T @ src`` (a few long dot products) than on
    ``src @ w`` (many short axpys).
    """
    if 8 * w.shape[1] <= w.shape[0]:
        return np.ascontiguousarray(w.T), src
    return src, w


class _Plan:
    """Arrays and buffers of one closure (fresh buffers per plan).

    ``double``: the first layer's units are doubled (``[a, s a]``, one ``maximum``) rather than
    computed once and activated by ``multiply`` + ``maximum``.
    """

    def __init__(self, networks: Sequence[FrozenMLP], double: bool | None = None) -> None:
        nets = [_with_hidden(net.layers) for net in networks]
        self.d = nets[0][0][0].shape[0]
        # stacked first layer: per network its units then a constant unit
        cols, bias, spans, start = [], [], [], 0
        for layers in nets:
            w, b = layers[0]
            cols += [w, np.zeros((self.d, 1))]
            bias += [b, [1.0]]
            spans.append((start, start + w.shape[1] + 1))
            start += w.shape[1] + 1
        # the query is copied into x = [p, 1]: the bias is the weight row of that 1
        self.x = np.ones(self.d + 1)
        self.xv = self.x[: self.d]
        w1 = np.vstack([np.hstack(cols), np.concatenate(bias)[None, :]])
        self.double = w1.size <= DOUBLE_UP_TO if double is None else double
        if self.double:
            self.w1 = _doubled(w1)
            self.pre = np.empty(2 * start)
            self.pre_a, self.pre_b = self.pre[:start], self.pre[start:]
        else:
            self.w1 = np.ascontiguousarray(w1)
            self.pre, self.pre_a, self.pre_b = np.empty(start), None, np.empty(start)
        self.act = np.empty(start)
        # the rest of every network: hidden steps, then the output product's (left, right)
        self.tails = []
        for layers, (lo, hi) in zip(nets, spans, strict=True):
            src, steps = self.act[lo:hi], []
            for w, b in layers[1:-1]:
                steps.append(_hidden_step(w, b, src, double))
                src = steps[-1][-2]
            self.tails.append((tuple(steps), *_oriented(src, _output_matrix(*layers[-1]))))


def _query_converter(n_features: int) -> Callable[[Any], np.ndarray]:
    """Slow path of the input check: any array-like -> finite float64 ``(n_features,)``."""

    def convert(p: Any) -> np.ndarray:
        try:
            arr = np.asarray(p, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise MoEError(f"p must be a numeric array; could not convert it ({exc})") from None
        if arr.shape != (n_features,):
            raise MoEError(
                f"p must be a 1-D array of shape (n_features,) = ({n_features},), "
                f"got shape {arr.shape}"
            )
        if not np.isfinite(arr).all():
            raise MoEError("p contains NaN or infinity")
        return arr

    return convert


def build_predictor(
    networks: Sequence[FrozenMLP],
    *,
    gate: FrozenMLP | None = None,
    blend: float | None = None,
    checked: bool,
    double: bool | None = None,
) -> Predictor:
    """A one-query predictor for a single network, or for a gate choosing among ``networks``.

    Args:
        networks: The regressors (one for an SNN).
        gate: The classifier of a MoE: its argmax logit picks the regressor. ``None``: a
            single network.
        blend: With a gate, the softmax temperature T of a blended prediction
            ``sum_e softmax(logits / T)_e f_e(p)`` instead of the argmax expert's output.
        checked: Validate ``p`` (any array-like of shape ``(n_features,)``, finite) and
            serialise calls with a lock. Unchecked, ``p`` must be a finite float64 NumPy array
            of shape ``(n_features,)`` (else the result is undefined or NumPy raises), and the
            closure must not be called from two threads at once.
        double: Double the hidden units (all layers); ``None``: for each layer with at most
            ``DOUBLE_UP_TO`` weights.

    Returns:
        The closure ``p -> (n_outputs,)`` (a new array on every call).
    """
    plan = _Plan(networks if gate is None else [gate, *networks], double)
    # bound ``ndarray.dot`` methods: np.dot's __array_function__ dispatch costs ~0.1 us a call
    multiply, maximum, slope = np.multiply, np.maximum, LEAKY_SLOPE
    xv, x_dot, w1, pre, act = plan.xv, plan.x.dot, plan.w1, plan.pre, plan.act
    single = not plan.double
    pre_a, pre_b = (pre, plan.pre_b) if single else (plan.pre_a, plan.pre_b)

    def bound(steps: tuple) -> tuple:
        return tuple((left.dot, *rest) for left, *rest in steps)

    if gate is None:
        ((steps, left, right),) = plan.tails
        steps, out_dot = bound(steps), left.dot

        def forward(p: np.ndarray) -> np.ndarray:
            xv[...] = p
            x_dot(w1, pre)
            if single:
                multiply(pre, slope, out=pre_b)
            maximum(pre_a, pre_b, out=act)
            if steps:
                for s_dot, s_right, s_pre, s_a, s_b, s_act, s_single in steps:
                    s_dot(s_right, s_pre)
                    if s_single:
                        multiply(s_pre, slope, out=s_b)
                    maximum(s_a, s_b, out=s_act)
            return out_dot(right)

    else:
        (g_steps, g_left, g_right), *experts = plan.tails
        g_steps, g_dot = bound(g_steps), g_left.dot
        experts = [(bound(e_steps), e_left.dot, e_right) for e_steps, e_left, e_right in experts]
        logits = np.empty(gate.layers[-1][0].shape[1])
        argmax = logits.argmax
        deep = bool(g_steps) or any(e_steps for e_steps, _, _ in experts)
        shallow = [(e_dot, e_right) for _, e_dot, e_right in experts]

        if blend is None:
            def forward(p: np.ndarray) -> np.ndarray:
                xv[...] = p
                x_dot(w1, pre)
                if single:
                    multiply(pre, slope, out=pre_b)
                maximum(pre_a, pre_b, out=act)
                if deep:
                    for s_dot, s_right, s_pre, s_a, s_b, s_act, s_single in g_steps:
                        s_dot(s_right, s_pre)
                        if s_single:
                            multiply(s_pre, slope, out=s_b)
                        maximum(s_a, s_b, out=s_act)
                    g_dot(g_right, logits)
                    e_steps, e_dot, e_right = experts[argmax()]
                    for s_dot, s_right, s_pre, s_a, s_b, s_act, s_single in e_steps:
                        s_dot(s_right, s_pre)
                        if s_single:
                            multiply(s_pre, slope, out=s_b)
                        maximum(s_a, s_b, out=s_act)
                    return e_dot(e_right)
                g_dot(g_right, logits)
                e_dot, e_right = shallow[argmax()]
                return e_dot(e_right)

        else:  # every expert runs: a call per hidden layer costs little beside that
            exp, temperature = np.exp, float(blend)

            def advance(steps: tuple) -> None:
                for s_dot, s_right, s_pre, s_a, s_b, s_act, s_single in steps:
                    s_dot(s_right, s_pre)
                    if s_single:
                        multiply(s_pre, slope, out=s_b)
                    maximum(s_a, s_b, out=s_act)

            def forward(p: np.ndarray) -> np.ndarray:
                xv[...] = p
                x_dot(w1, pre)
                if single:
                    multiply(pre, slope, out=pre_b)
                maximum(pre_a, pre_b, out=act)
                advance(g_steps)
                g_dot(g_right, logits)
                weights = exp((logits - logits.max()) / temperature)
                weights /= weights.sum()
                out = None
                for weight, (e_steps, e_dot, e_right) in zip(weights, experts, strict=True):
                    advance(e_steps)
                    y = e_dot(e_right) * weight
                    out = y if out is None else out + y
                return out

    if not checked:
        return forward

    ndarray, float64, shape = np.ndarray, np.dtype(np.float64), (plan.d,)
    convert, isfinite, total = _query_converter(plan.d), math.isfinite, sum
    lock = threading.Lock()
    acquire, release = lock.acquire, lock.release

    def predict_one(p: Any) -> np.ndarray:
        if type(p) is not ndarray or p.dtype is not float64 or p.shape != shape:
            p = convert(p)
        # a NaN or an infinity makes the sum non-finite; so does a finite sum beyond ~1e308,
        # which the full check then lets through
        elif not isfinite(total(p.tolist())):
            p = convert(p)
        acquire()
        try:
            return forward(p)
        finally:
            release()

    return predict_one
