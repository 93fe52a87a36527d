"""Algorithm 1 compiled: the numerical kernels of the compiled engine (:mod:`chaos_naf.paper.compiled`).

The same algorithm as :mod:`chaos_naf.paper.algorithm` (the readable torch reference): the NAF
network of Fig. 3 and its gradient written out by hand, Adam, the soft target update of Eq. (13),
a whole behaviour of Algorithm 1 (lines 6–29: acting, the plant, phi, the reward of Eq. 6, the
replay buffer, the updates every k_p steps) and the greedy closed loop of the evaluation, all in
numba, with no Python per step.

Learners are independent, so every kernel that takes E learners runs them in parallel
(``numba.prange``), each on its own arrays: a learner's numbers do not depend on which learners
share the call or on the number of threads.

Layouts. A learner's weights are one flat vector of P entries in the order of
:attr:`~chaos_naf.paper.network.NAFEnsemble.params` (``W0`` (in, out) row by row, ``b0`` (out),
``W1``, ``b1``, ...), described by ``layout`` (L, 4): per layer the offsets of W and b, fan-in and
fan-out. Activations are kept batch-major, ``acts[l, b, :]``. The products are written as loops
whose innermost index runs over contiguous memory and carries no reduction (a row of ``W`` for the
forward pass and the weight gradient, a row of ``W^T`` for the input gradient), so that LLVM
vectorises them without reordering any sum: float32 throughout, as the reference network.

Plants. The maps the package ships are compiled here (``plant_step``: a kind and its parameters,
optionally in rescaled units); any other plant runs through the reference engine.
"""
from __future__ import annotations

import math
import os

os.environ.setdefault("NUMBA_SLP_VECTORIZE", "1")      # the vectoriser for the small dense layers
os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")  # no OpenMP: it would change torch's threads

import numpy as np  # noqa: E402
from numba import njit, prange  # noqa: E402

# Every kernel is compiled with numpy's error model: a float division is IEEE's (no Python
# ZeroDivisionError check, whose branch would keep LLVM from vectorising Adam's loop), which gives
# the same numbers for every divisor that is not zero.

__all__ = ["GUMOWSKI_MIRA", "HENON", "LOGISTIC", "HP_NAMES", "forward", "learner_update", "updates",
           "behaviours", "greedy_loops", "heads", "plant_steps"]

#: Plant kinds of :func:`plant_step`.
GUMOWSKI_MIRA, HENON, LOGISTIC = 0, 1, 2

#: The hyper-parameters a kernel reads from ``hp`` (an array of the network's dtype), in order.
HP_NAMES = ("gamma", "td_target_clip", "mu_scale", "learning_rate", "beta1", "beta2", "adam_eps", "beta",
            "one_minus_beta1", "one_minus_beta2", "one_minus_beta")


# ------------------------------------------------------------------------------------------ plants
@njit(cache=True, inline="always", error_model="numpy")
def _gm_f1(x, eta, c):
    return eta * x + c - c / (1.0 + x * x)


@njit(cache=True, inline="always", error_model="numpy")
def _plant_raw(kind, params, x0, x1, u0, Y, row):
    """The map at the state (x0, x1) (x1 unused for one dimension) and input u0, into ``Y[row]``."""
    if kind == GUMOWSKI_MIRA:
        b, eta, g = params[0], params[1], params[2]
        c = 2.0 * (1.0 - eta)
        x_next = x1 * (1.0 + b - 0.05 * b * x1 * x1) + _gm_f1(x0, eta, c) + g * u0
        Y[row, 0] = x_next
        Y[row, 1] = _gm_f1(x_next, eta, c) - x0
    elif kind == HENON:
        a, b, g = params[0], params[1], params[2]
        Y[row, 0] = 1.0 - a * x0 * x0 + x1 + g * u0
        Y[row, 1] = b * x0
    else:  # LOGISTIC
        r, g = params[0], params[1]
        Y[row, 0] = r * x0 * (1.0 - x0) + g * u0


@njit(cache=True, inline="always", error_model="numpy")
def plant_step(kind, params, rescaled, center, scale, X, U, Y, row):
    """``Y[row] = F(X[row], U[row])`` (the maps the kernels know have one input and at most two
    states); with ``rescaled``, in units ``z = (x - center) / scale``."""
    n = X.shape[1]
    x0 = X[row, 0]
    x1 = X[row, 1] if n > 1 else 0.0
    if rescaled:
        x0 = center[0] + scale * x0
        if n > 1:
            x1 = center[1] + scale * x1
    _plant_raw(kind, params, x0, x1, U[row, 0], Y, row)
    if rescaled:
        for i in range(n):
            Y[row, i] = (Y[row, i] - center[i]) / scale


@njit(cache=True, parallel=True, error_model="numpy")
def plant_steps(kind, params, rescaled, center, scale, x, u):
    """The plant for N states at once (the test against the numpy maps)."""
    out = np.empty_like(x)
    for i in prange(x.shape[0]):
        plant_step(kind, params, rescaled, center, scale, x, u, out, i)
    return out


# ------------------------------------------------------------------------------- dense products
# The three products of a layer (forward, weight gradient, input gradient) are all of one shape:
# ``out[j] = init[j] + sum_r S[r] V[r, offset + j]``, each output summed in the order of r, and
# each comes in pairs of rows that share V (two states, two inputs, two weight rows). Written with
# scalar accumulators, 32 per row and two rows at a time, which the SLP vectoriser packs into eight
# vector registers: eight independent chains hide the adder's latency, and no sum is reordered.
@njit(cache=True, inline="always", error_model="numpy")
def _relu(value, relu):
    """ReLU where ``relu`` (a select: NaN stays NaN, as torch's)."""
    return 0 if relu and value < 0 else value


@njit(cache=True, inline="always", error_model="numpy")
def _sum32x2(S, S2, V, offset, count, init, init2, out, out2):
    i1 = init[offset:offset + 32]
    i2 = init2[offset:offset + 32]
    a0, a1, a2, a3, a4, a5, a6, a7 = i1[0], i1[1], i1[2], i1[3], i1[4], i1[5], i1[6], i1[7]
    a8, a9, a10, a11, a12, a13, a14, a15 = i1[8], i1[9], i1[10], i1[11], i1[12], i1[13], i1[14], i1[15]
    a16, a17, a18, a19, a20, a21, a22, a23 = i1[16], i1[17], i1[18], i1[19], i1[20], i1[21], i1[22], i1[23]
    a24, a25, a26, a27, a28, a29, a30, a31 = i1[24], i1[25], i1[26], i1[27], i1[28], i1[29], i1[30], i1[31]
    c0, c1, c2, c3, c4, c5, c6, c7 = i2[0], i2[1], i2[2], i2[3], i2[4], i2[5], i2[6], i2[7]
    c8, c9, c10, c11, c12, c13, c14, c15 = i2[8], i2[9], i2[10], i2[11], i2[12], i2[13], i2[14], i2[15]
    c16, c17, c18, c19, c20, c21, c22, c23 = i2[16], i2[17], i2[18], i2[19], i2[20], i2[21], i2[22], i2[23]
    c24, c25, c26, c27, c28, c29, c30, c31 = i2[24], i2[25], i2[26], i2[27], i2[28], i2[29], i2[30], i2[31]
    for r in range(count):
        v = V[r, offset:offset + 32]
        s = S[r]
        s2 = S2[r]
        a0 += s * v[0]; a1 += s * v[1]; a2 += s * v[2]; a3 += s * v[3]
        a4 += s * v[4]; a5 += s * v[5]; a6 += s * v[6]; a7 += s * v[7]
        a8 += s * v[8]; a9 += s * v[9]; a10 += s * v[10]; a11 += s * v[11]
        a12 += s * v[12]; a13 += s * v[13]; a14 += s * v[14]; a15 += s * v[15]
        a16 += s * v[16]; a17 += s * v[17]; a18 += s * v[18]; a19 += s * v[19]
        a20 += s * v[20]; a21 += s * v[21]; a22 += s * v[22]; a23 += s * v[23]
        a24 += s * v[24]; a25 += s * v[25]; a26 += s * v[26]; a27 += s * v[27]
        a28 += s * v[28]; a29 += s * v[29]; a30 += s * v[30]; a31 += s * v[31]
        c0 += s2 * v[0]; c1 += s2 * v[1]; c2 += s2 * v[2]; c3 += s2 * v[3]
        c4 += s2 * v[4]; c5 += s2 * v[5]; c6 += s2 * v[6]; c7 += s2 * v[7]
        c8 += s2 * v[8]; c9 += s2 * v[9]; c10 += s2 * v[10]; c11 += s2 * v[11]
        c12 += s2 * v[12]; c13 += s2 * v[13]; c14 += s2 * v[14]; c15 += s2 * v[15]
        c16 += s2 * v[16]; c17 += s2 * v[17]; c18 += s2 * v[18]; c19 += s2 * v[19]
        c20 += s2 * v[20]; c21 += s2 * v[21]; c22 += s2 * v[22]; c23 += s2 * v[23]
        c24 += s2 * v[24]; c25 += s2 * v[25]; c26 += s2 * v[26]; c27 += s2 * v[27]
        c28 += s2 * v[28]; c29 += s2 * v[29]; c30 += s2 * v[30]; c31 += s2 * v[31]
    o1 = out[offset:offset + 32]
    o2 = out2[offset:offset + 32]
    o1[0], o1[1], o1[2], o1[3], o1[4], o1[5], o1[6], o1[7] = a0, a1, a2, a3, a4, a5, a6, a7
    o1[8], o1[9], o1[10], o1[11], o1[12], o1[13], o1[14], o1[15] = a8, a9, a10, a11, a12, a13, a14, a15
    o1[16], o1[17], o1[18], o1[19], o1[20], o1[21], o1[22], o1[23] = a16, a17, a18, a19, a20, a21, a22, a23
    o1[24], o1[25], o1[26], o1[27], o1[28], o1[29], o1[30], o1[31] = a24, a25, a26, a27, a28, a29, a30, a31
    o2[0], o2[1], o2[2], o2[3], o2[4], o2[5], o2[6], o2[7] = c0, c1, c2, c3, c4, c5, c6, c7
    o2[8], o2[9], o2[10], o2[11], o2[12], o2[13], o2[14], o2[15] = c8, c9, c10, c11, c12, c13, c14, c15
    o2[16], o2[17], o2[18], o2[19], o2[20], o2[21], o2[22], o2[23] = c16, c17, c18, c19, c20, c21, c22, c23
    o2[24], o2[25], o2[26], o2[27], o2[28], o2[29], o2[30], o2[31] = c24, c25, c26, c27, c28, c29, c30, c31


@njit(cache=True, inline="always", error_model="numpy")
def _sums2(S, S2, V, count, init, init2, out, out2, width):
    """``out[j] = init[j] + sum_{r < count} S[r] V[r, j]`` for ``j < width``, and the same for
    ``S2``: blocks of 32 outputs in :func:`_sum32x2`, the rest one at a time. The two rows may be
    one (an odd row is computed twice, written twice with the same numbers: init is read first)."""
    j = 0
    while j + 32 <= width:
        _sum32x2(S, S2, V, j, count, init, init2, out, out2)
        j += 32
    while j < width:
        acc, acc2 = init[j], init2[j]
        for r in range(count):
            acc += S[r] * V[r, j]
            acc2 += S2[r] * V[r, j]
        out[j], out2[j] = acc, acc2
        j += 1


@njit(cache=True, inline="always", error_model="numpy")
def _transpose(W, fan_in, fan_out, wt):
    """``W^T`` (fan_out, fan_in) in the scratch ``wt``."""
    WT = wt[:fan_out * fan_in].reshape((fan_out, fan_in))
    for k in range(fan_in):
        for o in range(fan_out):
            WT[o, k] = W[k, o]
    return WT


@njit(cache=True, inline="always", error_model="numpy")
def _sums1(S, V, count, init, out, width):
    """:func:`_sums2` for one row: ``out`` updated along the inputs (LLVM vectorises the loop over
    the outputs; each output's sum keeps the order of the inputs)."""
    for j in range(width):
        out[j] = init[j]
    for r in range(count):
        s, v = S[r], V[r]
        for j in range(width):
            out[j] += s * v[j]


@njit(cache=True, inline="always", error_model="numpy")
def _sum4x4(X, r0, r1, r2, r3, V, c0, c1, c2, c3, count, init, Y):
    """Four rows of four outputs: ``Y[i, j] = init[c_j] + sum_r X[r_i, r] V[r, c_j]``, sixteen chains."""
    a0, a1, a2, a3 = init[c0], init[c1], init[c2], init[c3]
    e0, e1, e2, e3 = a0, a1, a2, a3
    f0, f1, f2, f3 = a0, a1, a2, a3
    g0, g1, g2, g3 = a0, a1, a2, a3
    for r in range(count):
        v0, v1, v2, v3 = V[r, c0], V[r, c1], V[r, c2], V[r, c3]
        s, s1, s2, s3 = X[r0, r], X[r1, r], X[r2, r], X[r3, r]
        a0 += s * v0; a1 += s * v1; a2 += s * v2; a3 += s * v3
        e0 += s1 * v0; e1 += s1 * v1; e2 += s1 * v2; e3 += s1 * v3
        f0 += s2 * v0; f1 += s2 * v1; f2 += s2 * v2; f3 += s2 * v3
        g0 += s3 * v0; g1 += s3 * v1; g2 += s3 * v2; g3 += s3 * v3
    Y[0, 0], Y[0, 1], Y[0, 2], Y[0, 3] = a0, a1, a2, a3
    Y[1, 0], Y[1, 1], Y[1, 2], Y[1, 3] = e0, e1, e2, e3
    Y[2, 0], Y[2, 1], Y[2, 2], Y[2, 3] = f0, f1, f2, f3
    Y[3, 0], Y[3, 1], Y[3, 2], Y[3, 3] = g0, g1, g2, g3


@njit(cache=True, inline="always", error_model="numpy")
def _sum1x4(x, V, c0, c1, c2, c3, count, init, Y):
    """One row of four outputs: ``Y[0, j] = init[c_j] + sum_r x[r] V[r, c_j]``, four chains."""
    a0, a1, a2, a3 = init[c0], init[c1], init[c2], init[c3]
    for r in range(count):
        s = x[r]
        a0 += s * V[r, c0]; a1 += s * V[r, c1]; a2 += s * V[r, c2]; a3 += s * V[r, c3]
    Y[0, 0], Y[0, 1], Y[0, 2], Y[0, 3] = a0, a1, a2, a3


@njit(cache=True, inline="always", error_model="numpy")
def _narrow_columns(h_in, W, bias, h_out, count, fan_in, lo, hi, relu, wt):
    """:func:`_narrow_rows` for many rows: ``h_in`` transposed in ``wt`` (fan_in, count), then one
    output at a time, ``y[b] = bias[o] + sum_k W[k, o] h_in[b, k]`` summed along k for all rows at
    once (the same sums in the same order)."""
    XT = wt[:fan_in * count].reshape((fan_in, count))
    for b in range(count):
        for k in range(fan_in):
            XT[k, b] = h_in[b, k]
    y = wt[fan_in * count:fan_in * count + count]
    for o in range(lo, hi):
        bias_o = bias[o]
        for b in range(count):
            y[b] = bias_o
        for k in range(fan_in):
            w, x = W[k, o], XT[k]
            for b in range(count):
                y[b] += w * x[b]
        for b in range(count):
            value = y[b]
            h_out[b, o] = 0 if relu and value < 0 else value


@njit(cache=True, inline="always", error_model="numpy")
def _narrow_rows(h_in, W, bias, h_out, count, fan_in, lo, hi, relu, wt):
    """:func:`_dense_rows` for the outputs ``lo <= o < hi``, at most four (the heads): four rows of
    four outputs at a time (a single row alone); outputs past ``hi`` and rows past ``count`` repeat
    the last one, and are not written."""
    if count >= 16:
        _narrow_columns(h_in, W, bias, h_out, count, fan_in, lo, hi, relu, wt)
        return
    last_o = hi - 1
    c0, c1, c2, c3 = lo, min(lo + 1, last_o), min(lo + 2, last_o), min(lo + 3, last_o)
    y4 = wt[:16].reshape((4, 4))
    b = 0
    while b < count:
        rows = min(4, count - b)
        if rows == 1:
            _sum1x4(h_in[b], W, c0, c1, c2, c3, fan_in, bias, y4)
        else:
            last = b + rows - 1
            _sum4x4(h_in, b, min(b + 1, last), min(b + 2, last), last, W, c0, c1, c2, c3, fan_in, bias, y4)
        for i in range(rows):
            for o in range(hi - lo):
                value = y4[i, o]
                h_out[b + i, lo + o] = 0 if relu and value < 0 else value
        b += 4


@njit(cache=True, inline="always", error_model="numpy")
def _dense_rows(h_in, W, bias, h_out, count, fan_in, fan_out, relu, wt, lo=0, hi=-1):
    """``h_out[b] = bias + h_in[b] @ W`` for the first ``count`` rows (ReLU with ``relu``), the
    outputs ``lo <= o < hi`` of a layer of at most four (``hi = -1``: all of them). Each output is
    summed in the order of the inputs: a wide layer 32 outputs of two rows at a time (an odd last
    row alone), one of at most four outputs (the heads) four rows at a time (:func:`_narrow_rows`)."""
    if fan_out <= 4:
        _narrow_rows(h_in, W, bias, h_out, count, fan_in, lo, fan_out if hi < 0 else hi, relu, wt)
        return
    b = 0
    while b + 1 < count:
        _sums2(h_in[b], h_in[b + 1], W, fan_in, bias, bias, h_out[b], h_out[b + 1], fan_out)
        b += 2
    if b < count:
        _sums1(h_in[b], W, fan_in, bias, h_out[b], fan_out)
    if relu:
        for b in range(count):
            y = h_out[b]
            for j in range(fan_out):
                y[j] = _relu(y[j], True)


@njit(cache=True, error_model="numpy")
def _weight_gradient(h_in, d_out, gW, gb, count, fan_in, fan_out, wt):
    """``gW += h_in[:count]^T d_out[:count]`` and ``gb += sum_b d_out[b]`` (sums in row order). For
    fewer than eight outputs the sums run along the inputs instead (``gW^T`` made in ``wt``)."""
    if fan_out >= 8:
        for k in range(0, fan_in, 2):
            k2 = min(k + 1, fan_in - 1)
            _sums2(h_in[:, k], h_in[:, k2], d_out, count, gW[k], gW[k2], gW[k], gW[k2], fan_out)
    else:
        GT = wt[:fan_out * fan_in].reshape((fan_out, fan_in))
        for o in range(fan_out):
            for k in range(fan_in):
                GT[o, k] = gW[k, o]
        for o in range(0, fan_out, 2):
            o2 = min(o + 1, fan_out - 1)
            _sums2(d_out[:, o], d_out[:, o2], h_in, count, GT[o], GT[o2], GT[o], GT[o2], fan_in)
        for k in range(fan_in):
            for o in range(fan_out):
                gW[k, o] = GT[o, k]
    for b in range(count):
        d = d_out[b]
        for o in range(fan_out):
            gb[o] += d[o]


@njit(cache=True, error_model="numpy")
def _input_gradient(d_out, WT, h_in, d_in, count, fan_in, fan_out, zeros):
    """``d_in[b] = (d_out[b] @ W^T) * (h_in[b] > 0)`` (the ReLU's gradient), ``WT`` = W^T (out, in)."""
    for b in range(0, count, 2):
        b2 = min(b + 1, count - 1)
        _sums2(d_out[b], d_out[b2], WT, fan_out, zeros, zeros, d_in[b], d_in[b2], fan_in)
    for b in range(count):
        y = d_in[b]
        x = h_in[b]
        for j in range(fan_in):
            y[j] = 0 if x[j] <= 0 else y[j]


# ----------------------------------------------------------------------------------------- network
@njit(cache=True, error_model="numpy")
def forward(theta, layout, acts, count, wt, lo=0, hi=-1):
    """The trunk and output layer for the first ``count`` rows of ``acts[0]``: ``acts[l + 1]`` holds
    layer l's output (ReLU but after the last layer); ``acts[L]`` the pre-activation heads, of
    which the outputs ``lo <= o < hi`` are computed (``hi = -1``: all; at most four outputs)."""
    L = layout.shape[0]
    for layer in range(L):
        w0, b0, fan_in, fan_out = layout[layer, 0], layout[layer, 1], layout[layer, 2], layout[layer, 3]
        W = theta[w0:w0 + fan_in * fan_out].reshape((fan_in, fan_out))
        bias = theta[b0:b0 + fan_out]
        top = layer == L - 1
        _dense_rows(acts[layer], W, bias, acts[layer + 1], count, fan_in, fan_out, not top, wt,
                    lo if top else 0, hi if top else -1)
    return acts[L]


@njit(cache=True, inline="always", error_model="numpy")
def _policy_into(out, count, m, mu_scale, u, u_row0):
    """``u[u_row0 + b, j] = mu_scale tanh(out[b, 1 + j])`` in the network's precision, as float64."""
    for b in range(count):
        for j in range(m):
            u[u_row0 + b, j] = mu_scale * math.tanh(out[b, 1 + j])


@njit(cache=True, error_model="numpy")
def learner_update(theta, target, adam_m, adam_v, step, layout, m, S, U, R, S_next, terminal, hp, hp64, clip_on,
                   work):
    """Lines 11–14 for one learner on one minibatch: the TD targets with the target network (line 12,
    ``V(s_out) = 0``), the gradient of the mean squared TD error (line 13, by hand), an Adam step and
    the soft update of the target (Eq. 13). ``step`` (1,) float64 is Adam's step count.
    ``hp`` holds :data:`HP_NAMES` in the network's dtype, ``hp64`` Adam's betas in float64 (for
    its bias corrections, as the reference computes them). ``work`` holds the scratch arrays
    (:func:`update_work`). Returns the TD loss before the step."""
    acts, acts_next, d_a, d_b, grad, wt, small, zeros = work
    B, n = S.shape
    L = layout.shape[0]
    gamma, clip, mu_scale = hp[0], hp[1], hp[2]
    for b in range(B):
        for i in range(n):
            acts[0, b, i] = S[b, i]
            acts_next[0, b, i] = S_next[b, i]
    out_next = forward(target, layout, acts_next, B, wt, 0, 1)   # V(s') only
    out = forward(theta, layout, acts, B, wt)
    O = layout[L - 1, 3]
    loss = 0.0
    d_out = d_a
    two_over_b = 2.0 / B
    for b in range(B):
        value_next = out_next[b, 0]
        if terminal[b]:
            value_next = 0.0
        t = R[b] + gamma * value_next
        if clip_on and t > clip:
            t = clip
        # A = -1/2 |P_L^T (u - mu)|^2, P_L lower triangular (row-major entries), exp on the diagonal.
        # small: z at 1.., dA/dz at 1 + m.., tanh at 1 + 2m.., u - mu at 1 + 3m.., P_L at 1 + 4m..
        for o in range(O):
            d_out[b, o] = 0.0
        for r in range(m):
            tanh_r = math.tanh(out[b, 1 + r])
            small[1 + 2 * m + r] = tanh_r
            small[1 + 3 * m + r] = U[b, r] - mu_scale * tanh_r
            for c in range(r + 1):
                index = r * (r + 1) // 2 + c
                e = out[b, 1 + m + index]
                small[1 + 4 * m + index] = math.exp(e) if r == c else e
        advantage = 0.0
        for c in range(m):               # z_c = sum_{r >= c} L_rc d_r
            z = 0.0
            for r in range(c, m):
                z += small[1 + 4 * m + r * (r + 1) // 2 + c] * small[1 + 3 * m + r]
            small[1 + c] = z
            advantage += z * z
        q = out[b, 0] - 0.5 * advantage
        error = q - t
        loss += error * error
        dq = two_over_b * error
        d_out[b, 0] = dq
        for c in range(m):               # dA/dz_c = -z_c
            small[1 + m + c] = -small[1 + c] * dq
        for r in range(m):
            d_r = small[1 + 3 * m + r]
            dd = 0.0
            for c in range(r + 1):
                index = r * (r + 1) // 2 + c
                l_rc = small[1 + 4 * m + index]
                dz = small[1 + m + c]
                d_l = dz * d_r
                d_out[b, 1 + m + index] = d_l * l_rc if r == c else d_l
                dd += l_rc * dz
            tanh_r = small[1 + 2 * m + r]
            d_out[b, 1 + r] = -dd * mu_scale * (1.0 - tanh_r * tanh_r)
    # the gradient, layer by layer from the top
    for p in range(grad.shape[0]):
        grad[p] = 0.0
    d_cur, d_prev = d_a, d_b
    for layer in range(L - 1, -1, -1):
        w0, b0, fan_in, fan_out = layout[layer, 0], layout[layer, 1], layout[layer, 2], layout[layer, 3]
        W = theta[w0:w0 + fan_in * fan_out].reshape((fan_in, fan_out))
        gW = grad[w0:w0 + fan_in * fan_out].reshape((fan_in, fan_out))
        gb = grad[b0:b0 + fan_out]
        _weight_gradient(acts[layer], d_cur, gW, gb, B, fan_in, fan_out, wt)
        if layer > 0:
            WT = _transpose(W, fan_in, fan_out, wt)
            _input_gradient(d_cur, WT, acts[layer], d_prev, B, fan_in, fan_out, zeros)
            d_cur, d_prev = d_prev, d_cur
    # Adam (line 13), then theta_minus <- beta theta + (1 - beta) theta_minus (line 14, Eq. 13)
    lr, beta1, beta2, eps, beta = hp[3], hp[4], hp[5], hp[6], hp[7]
    one_b1, one_b2, one_beta = hp[8], hp[9], hp[10]
    step[0] += 1.0
    small[0] = 1.0 - hp64[0] ** step[0]        # the bias corrections in float64, then rounded
    c1 = small[0]
    small[0] = 1.0 - hp64[1] ** step[0]
    c2 = small[0]
    for p in range(grad.shape[0]):
        g = grad[p]
        mp = adam_m[p] * beta1 + one_b1 * g
        vp = adam_v[p] * beta2 + one_b2 * g * g
        adam_m[p] = mp
        adam_v[p] = vp
        theta[p] -= lr * ((mp / c1) / (math.sqrt(vp / c2) + eps))
        target[p] = beta * theta[p] + one_beta * target[p]
    return loss / B


@njit(cache=True, error_model="numpy")
def update_work(layout, batch, dtype_probe):
    """Scratch arrays of :func:`learner_update` for minibatches of ``batch`` rows, in the dtype of
    ``dtype_probe`` (an array of the network's dtype)."""
    L = layout.shape[0]
    width = layout[0, 2]
    for layer in range(L):
        width = max(width, layout[layer, 3])
    P = layout[L - 1, 1] + layout[L - 1, 3]
    dt = dtype_probe.dtype
    acts = np.zeros((L + 1, batch, width), dt)
    acts_next = np.zeros((L + 1, batch, width), dt)
    d_a = np.zeros((batch, width), dt)
    d_b = np.zeros((batch, width), dt)
    grad = np.zeros(P, dt)
    wt = np.zeros(max(width * width, (width + 1) * batch, 16), dt)
    small = np.zeros(1 + 4 * 8 + 64, dt)
    zeros = np.zeros(width, dt)
    return acts, acts_next, d_a, d_b, grad, wt, small, zeros


@njit(cache=True, parallel=True, error_model="numpy")
def updates(theta, target, adam_m, adam_v, steps, layout, m, S, U, R, S_next, terminal, hp, hp64, clip_on):
    """:func:`learner_update` for E learners on their minibatches (E, B, ·); returns the losses (E,)."""
    E, B = S.shape[0], S.shape[1]
    losses = np.empty(E)
    for i in prange(E):
        th, tg, am, av, st = theta[i].copy(), target[i].copy(), adam_m[i].copy(), adam_v[i].copy(), steps[i:i + 1].copy()
        lay, h, h64 = layout.copy(), hp.copy(), hp64.copy()
        work = update_work(lay, B, th)
        losses[i] = learner_update(th, tg, am, av, st, lay, m, S[i].copy(), U[i].copy(), R[i].copy(),
                                   S_next[i].copy(), terminal[i].copy(), h, h64, clip_on, work)
        theta[i], target[i], adam_m[i], adam_v[i], steps[i] = th, tg, am, av, st[0]
    return losses


@njit(cache=True, parallel=True, error_model="numpy")
def heads(theta, layout, states):
    """The output layer (before the heads' nonlinearities) of E learners for states (E, G, n): (E, G, O)."""
    E, G, n = states.shape
    L = layout.shape[0]
    O = layout[L - 1, 3]
    out = np.empty((E, G, O), theta.dtype)
    chunk = 64
    for i in prange(E):
        th, lay = theta[i].copy(), layout.copy()
        work = update_work(lay, chunk, th)
        acts, wt = work[0], work[5]
        for start in range(0, G, chunk):
            count = min(chunk, G - start)
            for b in range(count):
                for j in range(n):
                    acts[0, b, j] = states[i, start + b, j]
            result = forward(th, lay, acts, count, wt)
            for b in range(count):
                for o in range(O):
                    out[i, start + b, o] = result[b, o]
    return out


@njit(cache=True, error_model="numpy")
def policies(theta, layout, m, mu_scale, states):
    """The greedy policy ``mu(s) = mu_scale tanh(.)`` of E learners for float32 states (E, B, n),
    as float64 inputs (E, B, m): the arithmetic of :func:`behaviours` and :func:`greedy_loops`,
    whose inputs for a state do not depend on the other states evaluated with it."""
    out = heads(theta, layout, states)
    E, B = states.shape[0], states.shape[1]
    u = np.empty((E, B, m))
    for i in range(E):
        _policy_into(out[i], B, m, mu_scale, u[i], 0)
    return u


# ---------------------------------------------------------------------------------------- the loops
@njit(cache=True, inline="always", error_model="numpy")
def _phi(X, row, center, low, high, S):
    """Eq. (5) for ``X[row]``: ``S[row] = X[row] - center`` and whether it is in D (NaN is outside;
    S[row] is zero outside)."""
    n = X.shape[1]
    inside = True
    for j in range(n):
        if not (X[row, j] >= low[j] and X[row, j] <= high[j]):
            inside = False
    for j in range(n):
        S[row, j] = X[row, j] - center[j] if inside else 0.0
    return inside


@njit(cache=True, inline="always", error_model="numpy")
def _reward(S, S_next, row, U, u_row, inside_next, M1, M2, q):
    """Eq. (6) for the transition ``S[row] -> S_next[row]`` under ``U[u_row]``."""
    if not inside_next:
        return -q
    n, m = S.shape[1], U.shape[1]
    quad_s = 0.0
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += (S_next[row, i] - S[row, i]) * M1[i, j]
        quad_s += acc * (S_next[row, j] - S[row, j])
    quad_u = 0.0
    for j in range(m):
        acc = 0.0
        for i in range(m):
            acc += U[u_row, i] * M2[i, j]
        quad_u += acc * U[u_row, j]
    return -quad_s - quad_u


# Inside the parallel loops every array a learner's work touches is its own (copies of the shared
# weights and constants, written back at the end): numba counts references to arrays with atomic
# operations, and two threads counting on one shared array would take turns for its cache line.
@njit(cache=True, parallel=True, error_model="numpy")
def behaviours(theta, target, adam_m, adam_v, steps, layout, m, hp, hp64, clip_on,
               buffer, size, position, capacity, x0, delta, replay_draws,
               kind, params, rescaled, scale, plant_center, center, low, high, M1, M2, q,
               K, kp, I, learning_starts, batch):
    """Lines 6–29 of Algorithm 1, one behaviour of K transitions for each of E learners, in place:
    weights, target, Adam's moments and steps, the rings ``buffer`` (E, slots, 2n + m + 2) float32
    with ``size`` and ``position``. ``x0`` (E, n) are the starts, ``delta`` (K, E, m) the OU paths,
    ``replay_draws`` (E, updates, batch) uniform numbers in [0, 1) from each learner's replay stream
    (update j's index b is ``floor(draw * size)``). Returns the final states (E, n), the summed
    rewards and the stored transitions of the behaviour (E,), and the summed TD losses and count of
    updates (E,)."""
    E, n = x0.shape
    x_final = np.empty((E, n))
    reward_sum = np.zeros(E)
    stored = np.zeros(E, np.int64)
    loss_sum = np.zeros(E)
    loss_count = np.zeros(E, np.int64)
    for i in prange(E):
        th, tg, am, av = theta[i].copy(), target[i].copy(), adam_m[i].copy(), adam_v[i].copy()
        step = steps[i:i + 1].copy()
        lay, h, h64 = layout.copy(), hp.copy(), hp64.copy()
        pars, pc, c, lo, hi, m1, m2 = (params.copy(), plant_center.copy(), center.copy(), low.copy(), high.copy(),
                                       M1.copy(), M2.copy())
        noise = delta[:, i, :].copy()
        draws = replay_draws[i].copy()
        work = update_work(lay, batch, th)
        policy_work = update_work(lay, 1, th)
        policy_acts, policy_wt = policy_work[0], policy_work[5]
        Sb = np.empty((batch, n), th.dtype)
        Ub = np.empty((batch, m), th.dtype)
        Rb = np.empty(batch, th.dtype)
        Sn = np.empty((batch, n), th.dtype)
        Tb = np.empty(batch, np.bool_)
        x = x0[i:i + 1].copy()                    # (1, n): the state, and below its successor
        x_next, s, s_next = np.empty((1, n)), np.empty((1, n)), np.empty((1, n))
        u, mu = np.zeros((1, m)), np.zeros((1, m))
        ring = buffer[i]
        held, slot_next = size[i], position[i]
        rewards, count, losses, updates = 0.0, 0, 0.0, 0
        inside = _phi(x, 0, c, lo, hi, s)
        update = 0
        for k in range(K):                                              # line 8
            if k % kp == 0:                                              # line 9
                for _ in range(I):                                       # line 10
                    if held >= learning_starts:
                        for b in range(batch):                           # line 11
                            slot = int(draws[update, b] * held)
                            if slot >= held:
                                slot = held - 1
                            for j in range(n):
                                Sb[b, j] = ring[slot, j]
                                Sn[b, j] = ring[slot, n + m + 1 + j]
                            for j in range(m):
                                Ub[b, j] = ring[slot, n + j]
                            Rb[b] = ring[slot, n + m]
                            Tb[b] = ring[slot, 2 * n + m + 1] > 0.5
                        losses += learner_update(th, tg, am, av, step, lay, m, Sb, Ub, Rb, Sn, Tb, h, h64, clip_on,
                                                 work)
                        updates += 1
                    update += 1
            if inside:                                                   # line 19, u = mu(s) + delta
                for j in range(n):
                    policy_acts[0, 0, j] = s[0, j]
                out = forward(th, lay, policy_acts, 1, policy_wt, 1, 1 + m)
                _policy_into(out, 1, m, h[2], mu, 0)
                for j in range(m):
                    u[0, j] = mu[0, j] + noise[k, j]
            else:                                                        # line 26: no input outside D
                for j in range(m):
                    u[0, j] = 0.0
            plant_step(kind, pars, rescaled, pc, scale, x, u, x_next, 0)  # lines 20–21
            inside_next = _phi(x_next, 0, c, lo, hi, s_next)              # line 22
            if inside:
                r = _reward(s, s_next, 0, u, 0, inside_next, m1, m2, q)  # line 23
                slot = slot_next                                         # line 24
                for j in range(n):
                    ring[slot, j] = s[0, j]
                    ring[slot, n + m + 1 + j] = s_next[0, j]
                for j in range(m):
                    ring[slot, n + j] = u[0, j]
                ring[slot, n + m] = r
                ring[slot, 2 * n + m + 1] = 0.0 if inside_next else 1.0
                slot_next = (slot + 1) % capacity
                if held < capacity:
                    held += 1
                rewards += r
                count += 1
            for j in range(n):                                           # line 28
                x[0, j] = x_next[0, j]
                s[0, j] = s_next[0, j]
            inside = inside_next
        theta[i], target[i], adam_m[i], adam_v[i] = th, tg, am, av
        steps[i] = step[0]
        size[i], position[i] = held, slot_next
        x_final[i] = x[0]
        reward_sum[i], stored[i], loss_sum[i], loss_count[i] = rewards, count, losses, updates
    return x_final, reward_sum, stored, loss_sum, loss_count


@njit(cache=True, parallel=True, error_model="numpy")
def greedy_loops(theta, layout, m, mu_scale, starts, K, kind, params, rescaled, scale, plant_center,
                 center, low, high, M1, M2, q):
    """The greedy closed loop of E learners, ``u = mu(phi(x))`` in D and 0 outside (Algorithm 1 line
    26; non-finite inputs become 0), for K steps from the starts (E, B, n), with the rewards of Eq. (6)
    over the transitions that start in D. The policy is evaluated for the states in D only, those of
    a learner's B starts together. Returns the final states (E, B, n), the last inputs (E, B, m), the
    last moves ``||x_K - x_{K-1}||_inf`` (E, B), the reward sums and the transition counts (E, B)."""
    E, B, n = starts.shape
    final_state = np.empty((E, B, n))
    final_input = np.zeros((E, B, m))
    last_move = np.zeros((E, B))
    reward_sum = np.zeros((E, B))
    transitions = np.zeros((E, B), np.int64)
    for i in prange(E):
        th, lay = theta[i].copy(), layout.copy()
        pars, pc, c, lo, hi, m1, m2 = (params.copy(), plant_center.copy(), center.copy(), low.copy(), high.copy(),
                                       M1.copy(), M2.copy())
        work = update_work(lay, B, th)
        acts, wt = work[0], work[5]
        x = starts[i].copy()
        x_next = np.empty((B, n))
        s = np.zeros((B, n))
        s_next = np.zeros((B, n))
        inside = np.zeros(B, np.bool_)
        rows = np.empty(B, np.int64)
        mu = np.zeros((B, m))
        u = np.zeros((B, m))
        sums = np.zeros(B)
        counts = np.zeros(B, np.int64)
        moves = np.zeros(B)
        for b in range(B):
            inside[b] = _phi(x, b, c, lo, hi, s)
        for k in range(K):
            count = 0
            for b in range(B):
                if inside[b]:
                    rows[count] = b
                    for j in range(n):
                        acts[0, count, j] = s[b, j]
                    count += 1
                for j in range(m):
                    u[b, j] = 0.0
            if count:
                out = forward(th, lay, acts, count, wt, 1, 1 + m)
                _policy_into(out, count, m, mu_scale, mu, 0)
                for r in range(count):
                    for j in range(m):
                        value = mu[r, j]
                        u[rows[r], j] = value if math.isfinite(value) else 0.0
            for b in range(B):
                plant_step(kind, pars, rescaled, pc, scale, x, u, x_next, b)
                inside_next = _phi(x_next, b, c, lo, hi, s_next)
                if inside[b]:
                    sums[b] += _reward(s, s_next, b, u, b, inside_next, m1, m2, q)
                    counts[b] += 1
                if k == K - 1:
                    move = 0.0
                    for j in range(n):
                        move = max(move, abs(x_next[b, j] - x[b, j]))
                    moves[b] = move
                for j in range(n):
                    x[b, j] = x_next[b, j]
                    s[b, j] = s_next[b, j]
                inside[b] = inside_next
        final_state[i] = x
        final_input[i] = u
        last_move[i], reward_sum[i], transitions[i] = moves, sums, counts
    return final_state, final_input, last_move, reward_sum, transitions

