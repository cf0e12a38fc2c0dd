/* Compiled scene gathers and step bookkeeping (optional): the frame features of build_scene
 * (lasil_pyg/scene/build.py), the route gathers and progress rule (RouteArrays.points /
 * waypoints / advance, lasil_pyg/scene/gathers.py) and the simulator's move bookkeeping
 * (lasil_pyg/sim/simulator.py).
 *
 * frames(past, pmask, fut, fmask, wp, width, dest, light, vtype, origin, heading,
 *        out_past, out_fut, out_ctx, n_types, past_masked, fut_mode)
 * computes what build_scene's torch ops compute from the world-frame inputs of N agents
 * (the planes of _planar, the masked-past and masked-future rules, _frame_features without
 * the edge features, the one-hot type and light_block), for C-contiguous buffers:
 *
 *   past [N, P, 2], fut [N, F, 2] (or None), wp [N, W, 2]: float32 or float64, one type;
 *   pmask [N, P], fmask [N, F]: bool (or None where unused);
 *   width [N, W], dest [N, 2], light [N, 4], origin [N, 2], heading [N, 2]: float64;
 *   vtype [N]: int64 in [0, n_types);
 *   out_past [N, P, 2], out_fut [N, F, 2], out_ctx [N, n_types + 3 W + 8]: float32, the
 *   context's blocks in the layout's order (type, waypoints (x, y, width), light, dest).
 *
 * Per point p (as float64) of agent i with origin o and heading (c, s):
 *
 *   d = p - o; x = d.x * c + d.y * s; y = d.y * c - d.x * s,
 *
 * each operation rounded once in float64 (the torch ops: sub_, two products, add_ / sub_
 * with alpha 1), then multiplied by the point's mask where the torch path multiplies
 * (past_masked: past points, a masked one replaced by the current position first;
 * fut_mode 0: no future, zeros times 0; 1: all observed, no product; 2: a masked future
 * point set to 0 first, then times its mask), then rounded to float32. So the outputs are
 * bit-identical to the torch path (signed zeros included): no FMA contraction
 * (-ffp-contract=off, setup.py), no -ffast-math, FLT_EVAL_METHOD 0.
 * The light code is round-half-even of light[i, 0] (nearbyint, as torch.round), truncated
 * to an integer and clamped to [0, 2], as light_block does.
 *
 * advance(xy, start, length, rows, prog, pos, moved, route_ds, window, out) computes
 * RouteArrays.advance (the route-progress rule of the simulator and of prepare): xy [M, 2]
 * float32 route points, start / length [R], rows / prog [N] int64, pos [N, 2] and moved [N]
 * float32, out [N] int64 (may be prog). Per agent, candidate j = 0 .. window is the flat
 * point min(start + prog + j, start + length - 1); its squared distance d = (x - px)^2 +
 * (y - py)^2 in float32 (two squares, one sum), +inf unless (float)j <= ceilf(moved /
 * (float)route_ds) + 3; the result is the candidate of least d (the first one; the first NaN
 * if some d is NaN, as torch's min(dim).indices) minus start. Bit-identical to the torch ops.
 *
 * route_points(xy, width, edge, start, length, rows, prog, k, out_xy, out_width, out_edge)
 * gathers RouteArrays.points / waypoints: xy [M, 2] and width [M] float32, edge [M] int64,
 * start / length [R], rows / prog [N], k [K] int64; out_xy [N, K, 2], out_width [N, K]
 * float32 and (or None) out_edge [N] int64: for agent i and offset k_j the flat point
 * clamp(start + prog + k_j, start, start + length - 1) (its bits copied), and the edge of
 * min(start + prog, start + length - 1).
 *
 * bookkeep(idx, new, cur, hist, hist_mask, still, stuck_any, moved, stuck, dt, stuck_speed,
 *          stuck_after, fused_norm) is the simulator's move bookkeeping (Simulator._move
 * after the plan): idx [N] int64 slots, new / cur [N, 2] float32; in place on the state
 * hist [V, P, 2] float32, hist_mask [V, P] bool, still [V] float32, stuck_any [V] bool;
 * out moved [N] float32, stuck [N] bool. Per agent: its history shifted by one with new
 * appended (mask True), moved = |new - cur| (sqrtf of fmaf(dy, dy, dx * dx) with fused_norm,
 * as ATen's vectorised norm rounds it, else of dx * dx + dy * dy), speed = moved /
 * (float)dt, still = speed < (float)stuck_speed ? still + (float)dt : 0, stuck = still >=
 * (float)stuck_after (and stuck_any |= stuck). The caller checks which norm torch computes.
 * norm2(xy [N, 2] float32, out [N] float32, fused_norm): that norm alone (the probe).
 *
 * arrive(state, enter_step, slot_start, step, hist, dest, pos_k, act_k, removal_step,
 *        removal_code, xy, start, length, row, prog, goal_threshold, fused_norm, entering,
 *        exited, idx) -> (n_enter, n_idx) is the simulator's arrival at a step
 * (Simulator._arrive without a policy that decides exits itself): over the V slots, in
 * place on state [V] int8 (0 pending, 1 active, 2 removed), removal_step [V] int64 and
 * removal_code [V] int8; pos_k [V, 2] float32 and act_k [V] bool (the step's record row)
 * written; entering / exited [V] bool and idx [V] int64 (the first n_idx entries: the slots
 * still active, ascending) out. A pending slot whose entry step (enter_step) is its step
 * (step + slot_start[v], or step without slot_start) becomes active; an active slot records
 * its current position hist[v, P - 1]; it is removed with code 1 (goal) where |current -
 * dest| (the norm as above) <= (float)goal_threshold, else code 2 (end of route) where its
 * progress is at its route's last point and its position is past that point along the
 * route's final direction (((x - e.x) * (e.x - p.x) + (y - e.y) * (e.y - p.y)) > 0 with e the
 * last point and p the one before it, or a one-point route), its removal step being its
 * step. Route arrays as in advance; row / prog [V].
 *
 * lqr_columns(current, previous, has_prev, plan, speed, dt, fused_norm, cols) writes the
 * LQR smoother's input columns (PlanPostprocessor.smooth, lasil_pyg/sim/postprocess.py):
 * current / previous [N, 2], plan [N, n, 2], speed [N] (or None: 0) float32, has_prev [N]
 * bool, cols [n + 2, 2 N] float32 with cols[0, 2 i + c] = current, cols[1, ...] = v0 and
 * cols[2 + t, ...] = plan[i, t]: v0 = (current - previous) / (float)dt with a previous
 * position, else u * speed with u = f / max(|f|, 1e-6), f = plan[i, 0] - current (the norm
 * rounded as bookkeep's, fused_norm), as initial_velocity's torch ops.
 *
 * attention_logits(a_dst, a_src, src, dst, edge_attr, att, slope, logit, ptr) -> bool and
 * attention_weights(ex, ptr, edge_attr, agg) are EGATConv._inference_aggregate's edge work
 * around torch's exp_ (lasil_pyg/models/egat_conv.py): a_dst [N_t], a_src [N_s], att [D]
 * float32, src / dst [E] int64, edge_attr [E, D] float32 (D <= 4; or both None), logit [E]
 * float32 and ptr [N_t + 1] int64 out. attention_logits tests that dst is sorted and every
 * target has an edge (False otherwise, nothing else promised), writes the CSR row pointers
 * and per edge l = LeakyReLU((a_dst[dst] + a_src[src]) + ((e_0 att_0 + e_1 att_1) + ...))
 * minus its target's maximum (False too when some l is not finite). After exp_,
 * attention_weights turns ex into alpha = ex / (sum + 1e-16) (the sum over the target's
 * edges in edge order from 0) and, with edge_attr, writes agg [N_t, D] = the sums of
 * e * alpha in edge order (the scatter_add_ / index_add_ of the torch ops).
 *
 * node_inputs(past, pmask, ctx, div, log_cols, scale, out, logs) -> bool writes the network
 * input of node_inputs (lasil_pyg/scene/transforms.py) but its signed logs: past [N, P, 2],
 * ctx [N, C], div [C], out [N, 3 P + C], logs [N, L] float32, pmask [N, P] bool, log_cols
 * [L] int64 in [0, C): out = ((past / scale) * m, m, ctx / div) with m the mask as 0 / 1,
 * logs = |ctx[:, log_cols]| / scale (one rounding per op). False (out unspecified) when a
 * log column holds a value that is not finite: the caller uses the torch ops then.
 * signed_logs(ctx, log_cols, logs, out, offset) then writes out[:, offset + log_cols] =
 * sign(ctx[:, log_cols]) * logs (sign 1, -1 or +0 as torch.sign), logs being log1p'd by
 * torch in between (its vectorised log1p is not reproduced here).
 *
 * plan_world(out, d0, d1, past, pmask, eps, origin, heading, scale, cv_residual, world)
 * is GaussianPolicy's mean and Cholesky factor, one sample of it and frame_to_world in one
 * pass (LearnedPolicy.plan): out [N, F, 5], d0 / d1 [N, F] (the factor's diagonals before
 * the scale: softplus, computed by torch), past [N, P, 2], eps [N, F, 2] (or None: the
 * mean), origin / heading [N, 2], world [N, F, 2], all float32; pmask [N, P] bool. Per
 * agent and step t, in float32, one rounding per operation as the torch ops:
 *   v = (past[P-1] - past[P-2]) * (float)(pmask[P-2] && pmask[P-1]),
 *   mean = out[t, 0:2] * scale (+ past[P-1] + (float)(t + 1) * v with cv_residual),
 *   x = mean.x + eps.x * (d0 * scale),
 *   y = mean.y + (eps.y * (d1 * scale) + (out[t, 4] * scale) * eps.x),
 *   world = (c x - s y + o.x, s x + c y + o.y) with (c, s) the heading.
 *
 * neighbours(pos, batch, radius, max_neighbors, self_loop, out_src, out_dst) -> E (or None)
 * is neighbour_graph's search (lasil_pyg/scene/graph.py): pos [N, 2] float64, batch [N]
 * int64 or None, out_src / out_dst [N * (max_neighbors + 1)] int64. With batch, x is
 * shifted first as the KD-tree path shifts it (x + (double)b * span, span = (max x - min x)
 * + 4 radius + 10), so scenes never meet. Then a uniform grid of cells no smaller than
 * radius (points sorted by cell): per target i, in order, its self loop (self_loop), then
 * the max_neighbors others j of least d = sqrt(dx * dx + dy * dy) (dx = x_i - x_j, float64,
 * the KD-tree's distance) with d <= radius, by increasing (d, j); edges j -> i written to
 * the first E entries of out_src / out_dst. None (nothing written) when some position is not
 * finite, radius < 0 or not finite, or max_neighbors < 0: the caller searches otherwise.
 *
 * edge_attr(origin, heading, src, dst, out) is edge_features' arithmetic: origin / heading
 * [N, 2] float64, src / dst [E] int64 in [0, N), out [E, 2] or [E, 4] float32: dx, dy = the
 * source origin minus the target's, (c, s) the target's heading, out = (c dx + s dy, c dy -
 * s dx[, c c_j + s s_j, c s_j - s c_j]) with (c_j, s_j) the source's heading, each product
 * and sum rounded once in float64, then to float32, as the torch ops (tested bit for bit).
 *
 * finite(past, pmask, fut, fmask, wp, width, dest, light) -> bool: whether every value
 * build_scene's finiteness test looks at is finite (past points after the masked-point
 * replacement, futures after the masked-point zeroing, waypoints, widths, destinations,
 * light states); the caller runs the torch path (which names the bad input) otherwise.
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if !defined(FLT_EVAL_METHOD) || FLT_EVAL_METHOD != 0
#error "the frame kernel needs FLT_EVAL_METHOD 0 (the torch path is used without it)"
#endif
#ifdef __FAST_MATH__
#error "the frame kernel must not be built with -ffast-math (bit-identity)"
#endif
#ifdef __clang__
#pragma clang fp contract(off)
#elif !defined(__GNUC__) /* GCC: -ffp-contract=off (setup.py) */
#pragma STDC FP_CONTRACT OFF
#endif

#define LIGHT_CODES 3

typedef struct {
    Py_buffer v;
    int held;
} Buf;

/* obj as a C-contiguous buffer of ndim dimensions and item size `item` (0: 4 or 8, a
 * float); kind 'f' (float), 'b' (bool), 'q' (int64). None allowed where `optional`. */
static int get(PyObject *obj, Buf *b, int ndim, Py_ssize_t item, char kind, int writable,
               int optional, const char *name)
{
    b->held = 0;
    if (obj == Py_None) {
        if (optional)
            return 0;
        PyErr_Format(PyExc_ValueError, "frames: %s is required", name);
        return -1;
    }
    int flags = PyBUF_FORMAT | PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &b->v, flags) < 0)
        return -1;
    b->held = 1;
    const char *f = b->v.format;
    if (f != NULL && (f[0] == '<' || f[0] == '=' || f[0] == '@'))
        f++;
    int ok = b->v.ndim == ndim && f != NULL && f[1] == '\0';
    if (ok && kind == 'f')
        ok = (f[0] == 'f' && b->v.itemsize == 4 && item != 8) ||
             (f[0] == 'd' && b->v.itemsize == 8 && item != 4);
    else if (ok && kind == 'b')
        ok = f[0] == '?' && b->v.itemsize == 1;
    else if (ok && kind == 'i')
        ok = f[0] == 'b' && b->v.itemsize == 1;
    else if (ok)
        ok = (f[0] == 'q' || f[0] == 'l') && b->v.itemsize == 8;
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "frames: %s must be a C-contiguous %s array of %d "
                     "dimensions", name, kind == 'f' ? "float" : kind == 'b' ? "bool" :
                     kind == 'i' ? "int8" : "int64", ndim);
        return -1;
    }
    return 0;
}

static void release(Buf *b, int n)
{
    for (int i = 0; i < n; i++)
        if (b[i].held)
            PyBuffer_Release(&b[i].v);
}

/* whether every x[0 .. n-1] is in [0, hi) */
static int in_range(const int64_t *x, Py_ssize_t n, Py_ssize_t hi)
{
    for (Py_ssize_t i = 0; i < n; i++)
        if (x[i] < 0 || x[i] >= hi)
            return 0;
    return 1;
}

/* a ValueError with msg, every held buffer of b[0 .. n-1] released; NULL */
static PyObject *refuse(Buf *b, int n, const char *msg)
{
    PyErr_SetString(PyExc_ValueError, msg);
    release(b, n);
    return NULL;
}

/* get() for objects o[0 .. n-1] described by a spec string of one letter per buffer
 * ('f' float32, 'd' float64, 'b' bool, 'i' int8, 'q' int64; upper case: writable; a
 * trailing '?' after a letter: None allowed); 0, or -1 with every held buffer released
 * (error set). */
static int get_all(PyObject **o, Buf *b, int n, const int *ndim, const char *spec,
                   const char *const *names)
{
    for (int a = 0; a < n; a++)
        b[a].held = 0;
    for (int a = 0; a < n; a++, spec++) {
        char c = *spec;
        int writable = c >= 'A' && c <= 'Z';
        c = writable ? (char)(c - 'A' + 'a') : c;
        int optional = spec[1] == '?';
        spec += optional;
        char kind = c == 'd' ? 'f' : c;
        Py_ssize_t item = c == 'f' ? 4 : (c == 'd' || c == 'q' ? 8 : 1); /* b, i: 1 */
        if (get(o[a], &b[a], ndim[a], item, kind, writable, optional, names[a]) < 0) {
            release(b, n);
            return -1;
        }
    }
    return 0;
}

/* element j of a float32 (is64 0) or float64 buffer, as float64 (exact) */
static inline double ld(const void *p, Py_ssize_t j, int is64)
{
    return is64 ? ((const double *)p)[j] : (double)((const float *)p)[j];
}

/* the frame coordinates of (px, py) for origin (ox, oy), heading (c, s) */
static inline void to_frame(double px, double py, double ox, double oy, double c, double s,
                            double *x, double *y)
{
    double dx = px - ox, dy = py - oy;
    double cx = dx * c, sy = dy * s; /* loc[0] = c dx, sw[1] = s dy */
    double cy = dy * c, sx = dx * s; /* loc[1] = c dy, sw[0] = s dx */
    *x = cx + sy;
    *y = cy - sx;
}

static void frames_run(const void *past, const uint8_t *pm, const void *fut, const uint8_t *fm,
                       const void *wp, const double *width, const double *dest,
                       const double *light, const int64_t *vtype, const double *origin,
                       const double *heading, float *op, float *of, float *oc, Py_ssize_t n,
                       Py_ssize_t P, Py_ssize_t F, Py_ssize_t W, Py_ssize_t n_types, int is64,
                       int past_masked, int fut_mode)
{
    const Py_ssize_t C = n_types + 3 * W + LIGHT_CODES + 3 + 2;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double ox = origin[2 * i], oy = origin[2 * i + 1];
        const double c = heading[2 * i], s = heading[2 * i + 1];
        double x, y;
        /* past: a masked point is the current position, then times the mask */
        const Py_ssize_t cur = (i * P + P - 1) * 2;
        for (Py_ssize_t k = 0; k < P; k++) {
            Py_ssize_t j = (i * P + k) * 2;
            int keep = !past_masked || pm[i * P + k];
            Py_ssize_t at = keep ? j : cur;
            to_frame(ld(past, at, is64), ld(past, at + 1, is64), ox, oy, c, s, &x, &y);
            if (past_masked) {
                double m = keep ? 1.0 : 0.0;
                x = x * m;
                y = y * m;
            }
            op[j] = (float)x;
            op[j + 1] = (float)y;
        }
        /* future: 0: none (zeros, times 0); 1: all observed; 2: masked ones 0, times mask */
        for (Py_ssize_t k = 0; k < F; k++) {
            Py_ssize_t j = (i * F + k) * 2;
            int obs = fut_mode == 1 || (fut_mode == 2 && fm[i * F + k]);
            double px = obs ? ld(fut, j, is64) : 0.0, py = obs ? ld(fut, j + 1, is64) : 0.0;
            to_frame(px, py, ox, oy, c, s, &x, &y);
            if (fut_mode != 1) {
                double m = obs ? 1.0 : 0.0;
                x = x * m;
                y = y * m;
            }
            of[j] = (float)x;
            of[j + 1] = (float)y;
        }
        float *row = oc + i * C;
        /* type one-hot */
        for (Py_ssize_t t = 0; t < n_types; t++)
            row[t] = t == vtype[i] ? 1.0f : 0.0f;
        /* waypoints (x, y, width) */
        float *w = row + n_types;
        for (Py_ssize_t k = 0; k < W; k++) {
            Py_ssize_t j = (i * W + k) * 2;
            to_frame(ld(wp, j, is64), ld(wp, j + 1, is64), ox, oy, c, s, &x, &y);
            w[3 * k] = (float)x;
            w[3 * k + 1] = (float)y;
            w[3 * k + 2] = (float)width[i * W + k];
        }
        /* light: one-hot code + the three times */
        float *l = w + 3 * W;
        double code_f = nearbyint(light[4 * i]);
        /* torch's float -> int64 conversion of an out-of-range value gives INT64_MIN here */
        int64_t code = (code_f >= -9.2233720368547758e18 && code_f < 9.2233720368547758e18)
                           ? (int64_t)code_f : INT64_MIN;
        code = code < 0 ? 0 : (code > LIGHT_CODES - 1 ? LIGHT_CODES - 1 : code);
        for (int t = 0; t < LIGHT_CODES; t++)
            l[t] = t == code ? 1.0f : 0.0f;
        for (int t = 0; t < 3; t++)
            l[LIGHT_CODES + t] = (float)light[4 * i + 1 + t];
        /* destination */
        float *d = l + LIGHT_CODES + 3;
        to_frame(dest[2 * i], dest[2 * i + 1], ox, oy, c, s, &x, &y);
        d[0] = (float)x;
        d[1] = (float)y;
    }
}

static int finite_run(const void *past, const uint8_t *pm, const void *fut, const uint8_t *fm,
                      const void *wp, const double *width, const double *dest,
                      const double *light, Py_ssize_t n, Py_ssize_t P, Py_ssize_t F,
                      Py_ssize_t W, int is64)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        for (Py_ssize_t k = 0; k < P; k++) {
            if (pm != NULL && !pm[i * P + k])
                continue; /* replaced by the current position, itself tested */
            Py_ssize_t j = (i * P + k) * 2;
            if (!isfinite(ld(past, j, is64)) || !isfinite(ld(past, j + 1, is64)))
                return 0;
        }
        if (fut != NULL)
            for (Py_ssize_t k = 0; k < F; k++) {
                if (fm != NULL && !fm[i * F + k])
                    continue; /* zeroed */
                Py_ssize_t j = (i * F + k) * 2;
                if (!isfinite(ld(fut, j, is64)) || !isfinite(ld(fut, j + 1, is64)))
                    return 0;
            }
        for (Py_ssize_t k = 0; k < 2 * W; k++)
            if (!isfinite(ld(wp, i * 2 * W + k, is64)))
                return 0;
        for (Py_ssize_t k = 0; k < W; k++)
            if (!isfinite(width[i * W + k]))
                return 0;
        if (!isfinite(dest[2 * i]) || !isfinite(dest[2 * i + 1]))
            return 0;
        for (int k = 0; k < 4; k++)
            if (!isfinite(light[4 * i + k]))
                return 0;
    }
    return 1;
}

/* the shared inputs: past, pmask, fut, fmask, wp, width, dest, light -> b[0..7]; sizes */
static int inputs(PyObject **o, Buf *b, Py_ssize_t *n, Py_ssize_t *P, Py_ssize_t *F,
                  Py_ssize_t *W, int *is64)
{
    for (int a = 0; a < 8; a++)
        b[a].held = 0;
    static const char *names[8] = {"past", "pmask", "fut", "fmask", "wp", "width", "dest",
                                   "light"};
    if (get(o[0], &b[0], 3, 0, 'f', 0, 0, names[0]) < 0)
        return 0;
    Py_ssize_t item = b[0].v.itemsize;
    static const int ndim[8] = {3, 2, 3, 2, 3, 2, 2, 2};
    static const char kind[8] = {'f', 'b', 'f', 'b', 'f', 'f', 'f', 'f'};
    static const int optional[8] = {0, 1, 1, 1, 0, 0, 0, 0};
    for (int a = 1; a < 8; a++) {
        Py_ssize_t it = (a == 2 || a == 4) ? item : (kind[a] == 'f' ? 8 : 1);
        if (get(o[a], &b[a], ndim[a], it, kind[a], 0, optional[a], names[a]) < 0)
            return a;
    }
    *n = b[0].v.shape[0];
    *P = b[0].v.shape[1];
    *W = b[4].v.shape[1];
    *F = b[2].held ? b[2].v.shape[1] : (b[3].held ? b[3].v.shape[1] : 0);
    *is64 = item == 8;
    int ok = b[0].v.shape[2] == 2 && *P >= 1 && b[4].v.shape[0] == *n && b[4].v.shape[2] == 2 &&
             b[5].v.shape[0] == *n && b[5].v.shape[1] == *W && b[6].v.shape[0] == *n &&
             b[6].v.shape[1] == 2 && b[7].v.shape[0] == *n && b[7].v.shape[1] == 4;
    if (ok && b[1].held)
        ok = b[1].v.shape[0] == *n && b[1].v.shape[1] == *P;
    if (ok && b[2].held)
        ok = b[2].v.shape[0] == *n && b[2].v.shape[2] == 2;
    if (ok && b[3].held)
        ok = b[3].v.shape[0] == *n && b[3].v.shape[1] == *F;
    if (!ok) {
        PyErr_SetString(PyExc_ValueError, "frames: past [N, P, 2], pmask [N, P], fut "
                        "[N, F, 2], fmask [N, F], wp [N, W, 2], width [N, W], dest [N, 2], "
                        "light [N, 4]");
        return 8;
    }
    return -1; /* all 8 held as asked */
}

static PyObject *finite_py(PyObject *self, PyObject *args)
{
    PyObject *o[8];
    Buf b[8];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOO:finite", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5],
                          &o[6], &o[7]))
        return NULL;
    Py_ssize_t n, P, F, W;
    int is64;
    if (inputs(o, b, &n, &P, &F, &W, &is64) >= 0) {
        release(b, 8);
        return NULL;
    }
    int ok;
    Py_BEGIN_ALLOW_THREADS
    ok = finite_run(b[0].v.buf, b[1].held ? b[1].v.buf : NULL, b[2].held ? b[2].v.buf : NULL,
                    b[3].held ? b[3].v.buf : NULL, b[4].v.buf, b[5].v.buf, b[6].v.buf,
                    b[7].v.buf, n, P, F, W, is64);
    Py_END_ALLOW_THREADS
    release(b, 8);
    return PyBool_FromLong(ok);
}

static PyObject *frames_py(PyObject *self, PyObject *args)
{
    PyObject *o[14];
    Py_ssize_t n_types;
    int past_masked, fut_mode;
    Buf b[14];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOOnpi:frames", &o[0], &o[1], &o[2], &o[3],
                          &o[4], &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &o[11], &o[12],
                          &o[13], &n_types, &past_masked, &fut_mode))
        return NULL;
    Py_ssize_t n, P, F, W;
    int is64;
    for (int a = 8; a < 14; a++)
        b[a].held = 0;
    if (inputs(o, b, &n, &P, &F, &W, &is64) >= 0) {
        release(b, 14);
        return NULL;
    }
    int got = 8;
    const char *names[6] = {"vtype", "origin", "heading", "out_past", "out_fut", "out_ctx"};
    const int ndim[6] = {1, 2, 2, 3, 3, 2};
    const char kind[6] = {'q', 'f', 'f', 'f', 'f', 'f'};
    const Py_ssize_t item[6] = {8, 8, 8, 4, 4, 4};
    for (; got < 14; got++)
        if (get(o[got], &b[got], ndim[got - 8], item[got - 8], kind[got - 8], got >= 11, 0,
                names[got - 8]) < 0) {
            release(b, 14);
            return NULL;
        }
    if (!b[2].held && !b[3].held) /* no future: its length is the output's */
        F = b[12].v.shape[1];
    const Py_ssize_t C = n_types + 3 * W + LIGHT_CODES + 3 + 2;
    int ok = n_types >= 1 && fut_mode >= 0 && fut_mode <= 2 &&
             (fut_mode == 0 || b[2].held) && (fut_mode != 2 || b[3].held) &&
             (!past_masked || b[1].held) && b[8].v.shape[0] == n && b[9].v.shape[0] == n &&
             b[9].v.shape[1] == 2 && b[10].v.shape[0] == n && b[10].v.shape[1] == 2 &&
             b[11].v.shape[0] == n && b[11].v.shape[1] == P && b[11].v.shape[2] == 2 &&
             b[12].v.shape[0] == n && b[12].v.shape[1] == F && b[12].v.shape[2] == 2 &&
             b[13].v.shape[0] == n && b[13].v.shape[1] == C;
    const int64_t *vt = b[8].v.buf;
    ok = ok && in_range(vt, n, n_types);
    if (!ok)
        return refuse(b, 14, "frames: vtype [N] in [0, n_types), origin and "
                        "heading [N, 2], out_past [N, P, 2], out_fut [N, F, 2], out_ctx "
                        "[N, n_types + 3 W + 8], a future for fut_mode 1 / 2 and its mask "
                        "for 2, pmask with past_masked");
    Py_BEGIN_ALLOW_THREADS
    frames_run(b[0].v.buf, b[1].held ? b[1].v.buf : NULL, b[2].held ? b[2].v.buf : NULL,
               b[3].held ? b[3].v.buf : NULL, b[4].v.buf, b[5].v.buf, b[6].v.buf, b[7].v.buf,
               vt, b[9].v.buf, b[10].v.buf, b[11].v.buf, b[12].v.buf, b[13].v.buf, n, P, F, W,
               n_types, is64, past_masked, fut_mode);
    Py_END_ALLOW_THREADS
    release(b, 14);
    Py_RETURN_NONE;
}

/* every agent's route row in [0, r), inside the m points, of length >= 1; prog >= 0 */
static int routes_ok(const int64_t *st, const int64_t *len, const int64_t *rw,
                     const int64_t *pg, Py_ssize_t n, Py_ssize_t r, Py_ssize_t m)
{
    for (Py_ssize_t i = 0; i < n; i++)
        if (rw[i] < 0 || rw[i] >= r || len[rw[i]] < 1 || st[rw[i]] < 0 ||
            st[rw[i]] + len[rw[i]] > m || (pg != NULL && pg[i] < 0))
            return 0;
    return 1;
}

/* routes_ok over buffers b[xy], b[start], b[length], b[rows] and b[prog] (-1: none) */
static int routes_in(const Buf *b, int xy, int start, int length, int rows, int prog)
{
    const Py_ssize_t r = b[start].v.shape[0];
    return b[xy].v.shape[1] == 2 && b[length].v.shape[0] == r &&
           (prog < 0 || b[prog].v.shape[0] == b[rows].v.shape[0]) &&
           routes_ok(b[start].v.buf, b[length].v.buf, b[rows].v.buf,
                     prog < 0 ? NULL : b[prog].v.buf, b[rows].v.shape[0], r,
                     b[xy].v.shape[0]);
}

static void advance_run(const float *xy, const int64_t *start, const int64_t *length,
                        const int64_t *rows, const int64_t *prog, const float *pos,
                        const float *moved, float ds, Py_ssize_t window, int64_t *out,
                        Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t first = start[rows[i]], last = first + length[rows[i]] - 1;
        const float px = pos[2 * i], py = pos[2 * i + 1];
        const float reach = ceilf(moved[i] / ds) + 3.0f;
        const int64_t base = first + prog[i];
        int64_t best = base < last ? base : last;
        float least = 0.0f;
        for (Py_ssize_t j = 0; j <= window; j++) {
            const int64_t c = base + j < last ? base + j : last;
            float d;
            if ((float)j <= reach) {
                float dx = xy[2 * c] - px, dy = xy[2 * c + 1] - py;
                dx = dx * dx;
                dy = dy * dy;
                d = dx + dy;
            } else {
                d = INFINITY;
            }
            if (j == 0 || (least == least && !(d >= least))) { /* less, or the first NaN */
                least = d;
                best = c;
            }
        }
        out[i] = best - first;
    }
}

static PyObject *advance_py(PyObject *self, PyObject *args)
{
    PyObject *o[8];
    double ds;
    Py_ssize_t window;
    Buf b[8];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOdnO:advance", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &ds, &window, &o[7]))
        return NULL;
    static const int ndim[8] = {2, 1, 1, 1, 1, 2, 1, 1};
    static const char *const names[8] = {"xy", "start", "length", "rows", "prog", "pos",
                                         "moved", "out"};
    if (get_all(o, b, 8, ndim, "fqqqqffQ", names) < 0)
        return NULL;
    const Py_ssize_t n = b[3].v.shape[0];
    int ok = b[5].v.shape[0] == n && b[5].v.shape[1] == 2 && b[6].v.shape[0] == n &&
             b[7].v.shape[0] == n && window >= 0 && routes_in(b, 0, 1, 2, 3, 4);
    const int64_t *st = b[1].v.buf, *len = b[2].v.buf, *rw = b[3].v.buf, *pg = b[4].v.buf;
    if (!ok)
        return refuse(b, 8, "advance: xy [M, 2], start / length [R] (routes "
                        "inside xy, length >= 1), rows [N] in [0, R), prog [N] >= 0, pos "
                        "[N, 2], moved [N], out [N], window >= 0");
    Py_BEGIN_ALLOW_THREADS
    advance_run(b[0].v.buf, st, len, rw, pg, b[5].v.buf, b[6].v.buf, (float)ds, window,
                b[7].v.buf, n);
    Py_END_ALLOW_THREADS
    release(b, 8);
    return Py_NewRef(o[7]);
}

static PyObject *route_points_py(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    Buf b[11];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOO:route_points", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &o[8], &o[9], &o[10]))
        return NULL;
    static const int ndim[11] = {2, 1, 1, 1, 1, 1, 1, 1, 3, 2, 1};
    static const char *const names[11] = {"xy", "width", "edge", "start", "length", "rows",
                                          "prog", "k", "out_xy", "out_width", "out_edge"};
    if (get_all(o, b, 11, ndim, "ffqqqqqqFFQ?", names) < 0)
        return NULL;
    const Py_ssize_t m = b[0].v.shape[0], n = b[5].v.shape[0], K = b[7].v.shape[0];
    int ok = b[1].v.shape[0] == m && b[2].v.shape[0] == m && b[6].v.shape[0] == n &&
             b[8].v.shape[0] == n && b[8].v.shape[1] == K && b[8].v.shape[2] == 2 &&
             b[9].v.shape[0] == n && b[9].v.shape[1] == K &&
             (!b[10].held || b[10].v.shape[0] == n) && routes_in(b, 0, 3, 4, 5, -1);
    const int64_t *st = b[3].v.buf, *len = b[4].v.buf, *rw = b[5].v.buf, *pg = b[6].v.buf;
    if (!ok)
        return refuse(b, 11, "route_points: xy [M, 2], width / edge [M], start / "
                        "length [R] (routes inside xy, length >= 1), rows / prog [N] (rows in "
                        "[0, R)), k [K], out_xy [N, K, 2], out_width [N, K], out_edge [N]");
    const float *xy = b[0].v.buf;
    const float *w = b[1].v.buf;
    const int64_t *edge = b[2].v.buf, *k = b[7].v.buf;
    float *oxy = b[8].v.buf;
    float *ow = b[9].v.buf;
    int64_t *oe = b[10].held ? b[10].v.buf : NULL;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const int64_t first = st[rw[i]], last = first + len[rw[i]] - 1, at = first + pg[i];
        for (Py_ssize_t j = 0; j < K; j++) {
            int64_t f = at + k[j];
            f = f < first ? first : (f > last ? last : f);
            memcpy(oxy + 2 * (i * K + j), xy + 2 * f, 2 * sizeof(float)); /* the bits */
            ow[i * K + j] = w[f];
        }
        if (oe != NULL)
            oe[i] = edge[at < last ? at : last];
    }
    Py_END_ALLOW_THREADS
    release(b, 11);
    Py_RETURN_NONE;
}

static inline float norm2f(float dx, float dy, int fused)
{
    return sqrtf(fused ? fmaf(dy, dy, dx * dx) : dx * dx + dy * dy);
}

static PyObject *norm2_py(PyObject *self, PyObject *args)
{
    PyObject *o[2];
    int fused;
    Buf b[2] = {{.held = 0}, {.held = 0}};
    (void)self;
    if (!PyArg_ParseTuple(args, "OOp:norm2", &o[0], &o[1], &fused))
        return NULL;
    if (get(o[0], &b[0], 2, 4, 'f', 0, 0, "xy") < 0 || get(o[1], &b[1], 1, 4, 'f', 1, 0,
                                                           "out") < 0) {
        release(b, 2);
        return NULL;
    }
    const Py_ssize_t n = b[0].v.shape[0];
    if (b[0].v.shape[1] != 2 || b[1].v.shape[0] != n) {
        PyErr_SetString(PyExc_ValueError, "norm2: xy [N, 2], out [N]");
        release(b, 2);
        return NULL;
    }
    const float *xy = b[0].v.buf;
    float *out = b[1].v.buf;
    for (Py_ssize_t i = 0; i < n; i++)
        out[i] = norm2f(xy[2 * i], xy[2 * i + 1], fused);
    release(b, 2);
    Py_RETURN_NONE;
}

static PyObject *bookkeep_py(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    double dt, stuck_speed, stuck_after;
    int fused;
    Buf b[9];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOdddp:bookkeep", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &o[8], &dt, &stuck_speed, &stuck_after, &fused))
        return NULL;
    static const int ndim[9] = {1, 2, 2, 3, 2, 1, 1, 1, 1};
    static const char *const names[9] = {"idx", "new", "cur", "hist", "hist_mask", "still",
                                         "stuck_any", "moved", "stuck"};
    if (get_all(o, b, 9, ndim, "qffFBFBFB", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], v = b[3].v.shape[0], P = b[3].v.shape[1];
    int ok = b[1].v.shape[0] == n && b[1].v.shape[1] == 2 && b[2].v.shape[0] == n &&
             b[2].v.shape[1] == 2 && b[3].v.shape[2] == 2 && P >= 1 && b[4].v.shape[0] == v &&
             b[4].v.shape[1] == P && b[5].v.shape[0] == v && b[6].v.shape[0] == v &&
             b[7].v.shape[0] == n && b[8].v.shape[0] == n;
    const int64_t *idx = b[0].v.buf;
    ok = ok && in_range(idx, n, v);
    if (!ok)
        return refuse(b, 9, "bookkeep: idx [N] in [0, V), new / cur [N, 2], "
                        "hist [V, P, 2], hist_mask [V, P], still / stuck_any [V], moved / "
                        "stuck [N]");
    const float *nw = b[1].v.buf, *cur = b[2].v.buf;
    float *hist = b[3].v.buf, *still = b[5].v.buf, *moved = b[7].v.buf;
    uint8_t *mask = b[4].v.buf, *any = b[6].v.buf, *stuck = b[8].v.buf;
    const float fdt = (float)dt, fspeed = (float)stuck_speed, fafter = (float)stuck_after;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const Py_ssize_t s = idx[i];
        float *h = hist + s * P * 2;
        uint8_t *m = mask + s * P;
        memmove(h, h + 2, (size_t)(P - 1) * 2 * sizeof(float));
        memmove(m, m + 1, (size_t)(P - 1));
        h[2 * (P - 1)] = nw[2 * i];
        h[2 * (P - 1) + 1] = nw[2 * i + 1];
        m[P - 1] = 1;
        const float d = norm2f(nw[2 * i] - cur[2 * i], nw[2 * i + 1] - cur[2 * i + 1], fused);
        moved[i] = d;
        const float speed = d / fdt;
        const float st = speed < fspeed ? still[s] + fdt : 0.0f;
        still[s] = st;
        stuck[i] = st >= fafter;
        if (stuck[i])
            any[s] = 1;
    }
    Py_END_ALLOW_THREADS
    release(b, 9);
    Py_RETURN_NONE;
}

static PyObject *arrive_py(PyObject *self, PyObject *args)
{
    PyObject *o[19];
    long long step;
    double thr;
    int fused;
    Buf b[19];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOLOOOOOOOOOOOdpOOO:arrive", &o[0], &o[1], &o[2], &step,
                          &o[3], &o[4], &o[5], &o[6], &o[7], &o[8], &o[9], &o[10], &o[11],
                          &o[12], &o[13], &thr, &fused, &o[14], &o[15], &o[16]))
        return NULL;
    static const int ndim[17] = {1, 1, 1, 3, 2, 2, 1, 1, 1, 2, 1, 1, 1, 1, 1, 1, 1};
    static const char *const names[17] = {
        "state", "enter_step", "slot_start", "hist", "dest", "pos_k", "act_k",
        "removal_step", "removal_code", "xy", "start", "length", "row", "prog", "entering",
        "exited", "idx"};
    if (get_all(o, b, 17, ndim, "Iqq?ffFBQIfqqqqBBQ", names) < 0)
        return NULL;
    const Py_ssize_t v = b[0].v.shape[0], P = b[3].v.shape[1];
    int ok = b[1].v.shape[0] == v && (!b[2].held || b[2].v.shape[0] == v) &&
             b[3].v.shape[0] == v && b[3].v.shape[2] == 2 && P >= 1 && b[4].v.shape[0] == v &&
             b[4].v.shape[1] == 2 && b[5].v.shape[0] == v && b[5].v.shape[1] == 2 &&
             b[6].v.shape[0] == v && b[7].v.shape[0] == v && b[8].v.shape[0] == v &&
             b[12].v.shape[0] == v && b[14].v.shape[0] == v && b[15].v.shape[0] == v &&
             b[16].v.shape[0] == v && routes_in(b, 9, 10, 11, 12, 13);
    const int64_t *st = b[10].v.buf, *len = b[11].v.buf, *rw = b[12].v.buf, *pg = b[13].v.buf;
    if (!ok)
        return refuse(b, 17, "arrive: state / enter_step / slot_start / act_k / removal_step / "
                      "removal_code / row / prog / entering / exited / idx [V], hist [V, P, 2], "
                      "dest / pos_k [V, 2], xy [M, 2], start / length [R] (routes inside xy)");
    int8_t *state = b[0].v.buf, *code = b[8].v.buf;
    const int64_t *enter = b[1].v.buf, *slot_start = b[2].held ? b[2].v.buf : NULL;
    const float *hist = b[3].v.buf, *dest = b[4].v.buf, *xy = b[9].v.buf;
    float *pos = b[5].v.buf;
    uint8_t *act = b[6].v.buf, *entering = b[14].v.buf, *exited = b[15].v.buf;
    int64_t *rstep = b[7].v.buf, *idx = b[16].v.buf;
    const float fthr = (float)thr;
    Py_ssize_t n_enter = 0, n_idx = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < v; i++) {
        const int64_t s_i = slot_start != NULL ? slot_start[i] + step : step;
        entering[i] = state[i] == 0 && enter[i] == s_i;
        if (entering[i]) {
            state[i] = 1;
            n_enter++;
        }
        const int active = state[i] == 1;
        act[i] = (uint8_t)active;
        exited[i] = 0;
        if (!active)
            continue;
        const float x = hist[(i * P + P - 1) * 2], y = hist[(i * P + P - 1) * 2 + 1];
        pos[2 * i] = x;
        pos[2 * i + 1] = y;
        const int goal = norm2f(x - dest[2 * i], y - dest[2 * i + 1], fused) <= fthr;
        int eor = 0;
        const int64_t first = st[rw[i]], last = first + len[rw[i]] - 1;
        if (!goal && pg[i] >= last - first) {
            const int64_t before = last - 1 > first ? last - 1 : first;
            const float ex = xy[2 * last], ey = xy[2 * last + 1];
            const float px = xy[2 * before], py = xy[2 * before + 1];
            const float a = (x - ex) * (ex - px), c = (y - ey) * (ey - py);
            eor = (a + c > 0) || last <= first;
        }
        if (goal || eor) {
            state[i] = 2;
            rstep[i] = s_i;
            code[i] = goal ? 1 : 2;
            exited[i] = 1;
        } else {
            idx[n_idx++] = i;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 17);
    return Py_BuildValue("nn", n_enter, n_idx);
}

/* ------------------------------------------------------------ neighbour search */
/* first p in [a, b) with cy[p] >= key (cy sorted on [a, b)): a scan on short runs, where a
 * binary search's branches mispredict more than they save */
static Py_ssize_t first_row(const int64_t *cy, Py_ssize_t a, Py_ssize_t b, int64_t key)
{
    if (b - a <= 16) {
        while (a < b && cy[a] < key)
            a++;
        return a;
    }
    while (a < b) {
        Py_ssize_t mid = a + (b - a) / 2;
        if (cy[mid] < key)
            a = mid + 1;
        else
            b = mid;
    }
    return a;
}

/* the search of neighbours_py on x, y [n] (already shifted); E, or -1 (out of memory).
 * Columns of width >= radius (at most 4 n + 4096 of them: wider where the extent needs
 * more), rows of height >= radius; the points grouped by column (a counting sort), each
 * column sorted by row; a target's candidates are the rows r - 1 .. r + 1 of the columns
 * c - 1 .. c + 1, so every pair within radius is seen (the margin covers the rounding of
 * the divisions). */
static Py_ssize_t neighbours_run(const double *x, const double *y, Py_ssize_t n, double radius,
                                 Py_ssize_t m, int self_loop, int64_t *src, int64_t *dst)
{
    double x0 = x[0], x1 = x[0], y0 = y[0], y1 = y[0];
    for (Py_ssize_t i = 1; i < n; i++) {
        x0 = x[i] < x0 ? x[i] : x0; x1 = x[i] > x1 ? x[i] : x1;
        y0 = y[i] < y0 ? y[i] : y0; y1 = y[i] > y1 ? y[i] : y1;
    }
    const double cs = radius * (1.0 + 1e-6) + 1e-6, max_cols = 4.0 * (double)n + 4096.0;
    double csx = cs, csy = cs;
    if ((x1 - x0) / csx > max_cols - 2.0)
        csx = (x1 - x0) / (max_cols - 2.0) * (1.0 + 1e-6);
    if ((y1 - y0) / csy > 1e15)
        csy = (y1 - y0) / 1e15;
    const Py_ssize_t ncol = (Py_ssize_t)floor((x1 - x0) / csx) + 1;
    int64_t *cx = malloc((size_t)n * sizeof(int64_t)), *cy = malloc((size_t)n * sizeof(int64_t));
    Py_ssize_t *start = calloc((size_t)ncol + 2, sizeof(Py_ssize_t));
    Py_ssize_t *fill = malloc(((size_t)ncol + 1) * sizeof(Py_ssize_t));
    int64_t *ord = malloc((size_t)n * sizeof(int64_t)), *srow = malloc((size_t)n * sizeof(int64_t));
    double *sx = malloc((size_t)n * sizeof(double)), *sy = malloc((size_t)n * sizeof(double));
    double *best_d = malloc((size_t)(m + 1) * sizeof(double));
    int64_t *best_j = malloc((size_t)(m + 1) * sizeof(int64_t));
    Py_ssize_t e = -1;
    if (!cx || !cy || !start || !fill || !ord || !srow || !sx || !sy || !best_d || !best_j)
        goto done;
    for (Py_ssize_t i = 0; i < n; i++) {
        int64_t c = (int64_t)floor((x[i] - x0) / csx);
        cx[i] = c < 0 ? 0 : (c >= ncol ? ncol - 1 : c);
        cy[i] = (int64_t)floor((y[i] - y0) / csy);
        start[cx[i] + 2]++;
    }
    for (Py_ssize_t c = 0; c < ncol; c++) /* start[c + 1] = first slot of column c */
        start[c + 2] += start[c + 1];
    for (Py_ssize_t c = 0; c <= ncol; c++) /* column c: start[c + 1] .. start[c + 2] */
        fill[c] = start[c + 1];
    for (Py_ssize_t i = 0; i < n; i++) {
        Py_ssize_t p = fill[cx[i]]++;
        /* insertion by row within the column (stable: equal rows keep index order) */
        while (p > start[cx[i] + 1] && srow[p - 1] > cy[i]) {
            ord[p] = ord[p - 1]; srow[p] = srow[p - 1];
            p--;
        }
        ord[p] = i; srow[p] = cy[i];
    }
    for (Py_ssize_t p = 0; p < n; p++) {
        sx[p] = x[ord[p]];
        sy[p] = y[ord[p]];
    }
    /* outside the radius for sure: */
    const double d2_out = radius * radius * (1.0 + 1e-9) + DBL_MIN;
    /* the targets in grid order (their candidates are near in memory), each one's list
     * written after slot i (m + 1) (which its self loop may take), then compacted in target
     * order */
    const Py_ssize_t stride = m + 1;
    for (Py_ssize_t c = 0; c < ncol; c++) {
        const Py_ssize_t c0 = c > 0 ? c - 1 : 0, c1 = c + 1 < ncol ? c + 1 : ncol - 1;
        for (Py_ssize_t pi = start[c + 1]; pi < start[c + 2]; pi++) {
            const int64_t i = ord[pi], ri = srow[pi];
            const double xi = sx[pi], yi = sy[pi];
            Py_ssize_t kept = 0;
            for (Py_ssize_t cc = c0; cc <= c1; cc++) {
                const Py_ssize_t hi = start[cc + 2];
                for (Py_ssize_t p = first_row(srow, start[cc + 1], hi, ri - 1);
                     p < hi && srow[p] <= ri + 1; p++) {
                    const int64_t j = ord[p];
                    const double dx = xi - sx[p], dy = yi - sy[p];
                    const double d2 = dx * dx + dy * dy;
                    if (d2 > d2_out || j == i)
                        continue;
                    const double d = sqrt(d2); /* the KD-tree's distance */
                    if (!(d <= radius))
                        continue;
                    /* insert (d, j) into the best list of at most m, sorted by (d, j) */
                    Py_ssize_t at = kept;
                    while (at > 0 && (best_d[at - 1] > d
                                      || (best_d[at - 1] == d && best_j[at - 1] > j)))
                        at--;
                    if (at >= m)
                        continue;
                    for (Py_ssize_t q = kept < m ? kept : m - 1; q > at; q--) {
                        best_d[q] = best_d[q - 1];
                        best_j[q] = best_j[q - 1];
                    }
                    best_d[at] = d;
                    best_j[at] = j;
                    kept += kept < m;
                }
            }
            memcpy(src + i * stride + 1, best_j, (size_t)kept * sizeof(int64_t));
            cy[i] = kept; /* cy is free now: the count */
        }
    }
    e = 0; /* compaction: entry q of target i is read at i (m + 1) + 1 + q, written at e, and
            * e <= that (at most m + 1 edges per earlier target): none is lost */
    for (Py_ssize_t i = 0; i < n; i++) {
        if (self_loop) {
            src[e] = i;
            dst[e++] = i;
        }
        for (int64_t q = 0; q < cy[i]; q++) {
            src[e] = src[i * stride + 1 + q];
            dst[e++] = i;
        }
    }
done:
    free(cx); free(cy); free(start); free(fill); free(ord); free(srow); free(sx); free(sy);
    free(best_d); free(best_j);
    return e;
}

static PyObject *neighbours_py(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    double radius;
    Py_ssize_t m;
    int self_loop;
    Buf b[4];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOdnpOO:neighbours", &o[0], &o[1], &radius, &m, &self_loop,
                          &o[2], &o[3]))
        return NULL;
    static const int nd[4] = {2, 1, 1, 1};
    static const char *const names[4] = {"pos", "batch", "out_src", "out_dst"};
    if (get_all(o, b, 4, nd, "dq?QQ", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0];
    if (b[0].v.shape[1] != 2 || (b[1].held && b[1].v.shape[0] != n) || m < 0
        || b[2].v.shape[0] < n * (m + 1) || b[3].v.shape[0] < n * (m + 1))
        return refuse(b, 4, "neighbours: pos [N, 2], batch [N] or None, out_src / out_dst "
                            "[>= N * (max_neighbors + 1)], max_neighbors >= 0");
    if (!isfinite(radius) || radius < 0.0) {
        release(b, 4);
        Py_RETURN_NONE;
    }
    const double *pos = b[0].v.buf;
    const int64_t *batch = b[1].held ? b[1].v.buf : NULL;
    double *x = malloc((size_t)(n > 0 ? n : 1) * sizeof(double));
    double *y = malloc((size_t)(n > 0 ? n : 1) * sizeof(double));
    if (x == NULL || y == NULL) {
        free(x);
        free(y);
        release(b, 4);
        return PyErr_NoMemory();
    }
    int finite = 1;
    for (Py_ssize_t i = 0; i < n; i++) {
        x[i] = pos[2 * i];
        y[i] = pos[2 * i + 1];
        finite &= isfinite(x[i]) && isfinite(y[i]);
    }
    Py_ssize_t e = 0;
    if (finite && n > 0) {
        if (batch != NULL) { /* the KD-tree path's shift, the same float operations */
            double lo = x[0], hi = x[0];
            for (Py_ssize_t i = 1; i < n; i++) {
                lo = x[i] < lo ? x[i] : lo;
                hi = x[i] > hi ? x[i] : hi;
            }
            const double span = (hi - lo) + 4.0 * radius + 10.0;
            for (Py_ssize_t i = 0; i < n; i++)
                x[i] += (double)batch[i] * span;
            for (Py_ssize_t i = 0; i < n; i++)
                finite &= isfinite(x[i]);
        }
        if (finite) {
            Py_BEGIN_ALLOW_THREADS
            e = neighbours_run(x, y, n, radius, m, self_loop, b[2].v.buf, b[3].v.buf);
            Py_END_ALLOW_THREADS
        }
    }
    free(x);
    free(y);
    release(b, 4);
    if (!finite)
        Py_RETURN_NONE;
    if (e < 0)
        return PyErr_NoMemory();
    return PyLong_FromSsize_t(e);
}

static PyObject *edge_attr_py(PyObject *self, PyObject *args)
{
    PyObject *o[5];
    Buf b[5];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOO:edge_attr", &o[0], &o[1], &o[2], &o[3], &o[4]))
        return NULL;
    static const int nd[5] = {2, 2, 1, 1, 2};
    static const char *const names[5] = {"origin", "heading", "src", "dst", "out"};
    if (get_all(o, b, 5, nd, "ddqqF", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], E = b[2].v.shape[0], D = b[4].v.shape[1];
    if (b[0].v.shape[1] != 2 || b[1].v.shape[0] != n || b[1].v.shape[1] != 2
        || b[3].v.shape[0] != E || b[4].v.shape[0] != E || (D != 2 && D != 4))
        return refuse(b, 5, "edge_attr: origin / heading [N, 2], src / dst [E], out [E, 2 or 4]");
    const int64_t *src = b[2].v.buf, *dst = b[3].v.buf;
    if (!in_range(src, E, n) || !in_range(dst, E, n))
        return refuse(b, 5, "edge_attr: an edge index is outside [0, N)");
    const double *org = b[0].v.buf, *hd = b[1].v.buf;
    float *out = b[4].v.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t k = 0; k < E; k++) {
        const int64_t j = src[k], i = dst[k];
        const double dx = org[2 * j] - org[2 * i], dy = org[2 * j + 1] - org[2 * i + 1];
        const double c = hd[2 * i], s = hd[2 * i + 1];
        float *row = out + k * D;
        row[0] = (float)(c * dx + s * dy);
        row[1] = (float)(c * dy - s * dx);
        if (D == 4) {
            const double cj = hd[2 * j], sj = hd[2 * j + 1];
            row[2] = (float)(c * cj + s * sj);
            row[3] = (float)(c * sj - s * cj);
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 5);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------ the policy's plan */
static PyObject *plan_world_py(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    double scale_d;
    int cv;
    Buf b[9];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOOOdpO:plan_world", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &o[5], &o[6], &o[7], &scale_d, &cv, &o[8]))
        return NULL;
    static const int nd[9] = {3, 2, 2, 3, 2, 3, 2, 2, 3};
    static const char *const names[9] = {"out", "d0", "d1", "past", "pmask", "eps", "origin",
                                         "heading", "world"};
    if (get_all(o, b, 9, nd, "ffffbf?ffF", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], F = b[0].v.shape[1], P = b[3].v.shape[1];
    const Py_buffer *v = NULL;
    int ok = b[0].v.shape[2] == 5 && P >= 2 && b[3].v.shape[0] == n && b[3].v.shape[2] == 2
             && b[4].v.shape[0] == n && b[4].v.shape[1] == P;
    for (int a = 1; ok && a <= 2; a++)
        ok = b[a].v.shape[0] == n && b[a].v.shape[1] == F;
    for (int a = 5; ok && a <= 8; a++) {
        v = &b[a].v;
        if (a == 5 && !b[a].held)
            continue;
        ok = v->shape[0] == n && v->shape[v->ndim - 1] == 2 && (v->ndim == 2 || v->shape[1] == F);
    }
    if (!ok)
        return refuse(b, 9, "plan_world: out [N, F, 5], d0 / d1 [N, F], past [N, P >= 2, 2], "
                            "pmask [N, P], eps / world [N, F, 2], origin / heading [N, 2]");
    const float *out = b[0].v.buf, *d0 = b[1].v.buf, *d1 = b[2].v.buf, *past = b[3].v.buf;
    const uint8_t *pm = b[4].v.buf;
    const float *eps = b[5].held ? b[5].v.buf : NULL, *org = b[6].v.buf, *hd = b[7].v.buf;
    float *world = b[8].v.buf;
    const float scale = (float)scale_d;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const float *last = past + 2 * (i * P + P - 1), *prev = last - 2;
        const float m = (pm[i * P + P - 2] && pm[i * P + P - 1]) ? 1.0f : 0.0f;
        const float vx = (last[0] - prev[0]) * m, vy = (last[1] - prev[1]) * m;
        const float c = hd[2 * i], s = hd[2 * i + 1], ox = org[2 * i], oy = org[2 * i + 1];
        for (Py_ssize_t t = 0; t < F; t++) {
            const Py_ssize_t it = i * F + t;
            const float *row = out + 5 * it;
            float x = row[0] * scale, y = row[1] * scale;
            if (cv) {
                const float k = (float)(t + 1);
                x = x + (last[0] + k * vx);
                y = y + (last[1] + k * vy);
            }
            if (eps != NULL) {
                const float e0 = eps[2 * it], e1 = eps[2 * it + 1];
                const float l00 = d0[it] * scale, l10 = row[4] * scale, l11 = d1[it] * scale;
                x = x + e0 * l00;
                y = y + (e1 * l11 + l10 * e0);
            }
            world[2 * it] = (c * x - s * y) + ox;
            world[2 * it + 1] = (s * x + c * y) + oy;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 9);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------ network inputs */
static PyObject *node_inputs_py(PyObject *self, PyObject *args)
{
    PyObject *o[7];
    double scale_d;
    Buf b[7];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOdOO:node_inputs", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &scale_d, &o[5], &o[6]))
        return NULL;
    static const int nd[7] = {3, 2, 2, 1, 1, 2, 2};
    static const char *const names[7] = {"past", "pmask", "ctx", "div", "log_cols", "out",
                                         "logs"};
    if (get_all(o, b, 7, nd, "fbffqFF", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], P = b[0].v.shape[1], C = b[2].v.shape[1];
    const Py_ssize_t L = b[4].v.shape[0], W = 3 * P + C;
    if (b[0].v.shape[2] != 2 || b[1].v.shape[0] != n || b[1].v.shape[1] != P
        || b[2].v.shape[0] != n || b[3].v.shape[0] != C || b[5].v.shape[0] != n
        || b[5].v.shape[1] != W || b[6].v.shape[0] != n || b[6].v.shape[1] != L)
        return refuse(b, 7, "node_inputs: past [N, P, 2], pmask [N, P], ctx [N, C], div [C], "
                            "out [N, 3 P + C], logs [N, L]");
    const int64_t *cols = b[4].v.buf;
    if (!in_range(cols, L, C))
        return refuse(b, 7, "node_inputs: a log column is outside [0, C)");
    const float *restrict past = b[0].v.buf, *restrict ctx = b[2].v.buf;
    const float *restrict div = b[3].v.buf;
    const uint8_t *restrict pm = b[1].v.buf;
    float *restrict out = b[5].v.buf, *restrict logs = b[6].v.buf;
    const float scale = (float)scale_d;
    int finite = 1;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        float *restrict row = out + i * W;
        const float *restrict c = ctx + i * C, *restrict p = past + 2 * i * P;
        const uint8_t *restrict mk = pm + i * P;
        for (Py_ssize_t k = 0; k < 2 * P; k++) /* contiguous: vectorised divisions */
            row[k] = (p[k] / scale) * (mk[k >> 1] ? 1.0f : 0.0f);
        for (Py_ssize_t k = 0; k < P; k++)
            row[2 * P + k] = mk[k] ? 1.0f : 0.0f;
        for (Py_ssize_t k = 0; k < C; k++)
            row[3 * P + k] = c[k] / div[k];
        for (Py_ssize_t k = 0; k < L; k++) {
            const float x = c[cols[k]];
            finite &= isfinite(x) != 0;
            logs[i * L + k] = fabsf(x) / scale;
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 7);
    return PyBool_FromLong(finite);
}

static PyObject *signed_logs_py(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Py_ssize_t offset;
    Buf b[4];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOn:signed_logs", &o[0], &o[1], &o[2], &o[3], &offset))
        return NULL;
    static const int nd[4] = {2, 1, 2, 2};
    static const char *const names[4] = {"ctx", "log_cols", "logs", "out"};
    if (get_all(o, b, 4, nd, "fqfF", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], C = b[0].v.shape[1], L = b[1].v.shape[0];
    const Py_ssize_t W = b[3].v.shape[1];
    if (b[2].v.shape[0] != n || b[2].v.shape[1] != L || b[3].v.shape[0] != n || offset < 0
        || offset + C > W)
        return refuse(b, 4, "signed_logs: ctx [N, C], logs [N, L], out [N, >= offset + C]");
    const int64_t *cols = b[1].v.buf;
    if (!in_range(cols, L, C))
        return refuse(b, 4, "signed_logs: a log column is outside [0, C)");
    const float *ctx = b[0].v.buf, *logs = b[2].v.buf;
    float *out = b[3].v.buf;
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t k = 0; k < L; k++) {
            const float x = ctx[i * C + cols[k]];
            const float sg = (float)((x > 0.0f) - (x < 0.0f)); /* branch-free; +0 at 0 */
            out[i * W + offset + cols[k]] = sg * logs[i * L + k];
        }
    release(b, 4);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------ EGAT attention */
static PyObject *attention_logits_py(PyObject *self, PyObject *args)
{
    PyObject *o[8];
    double slope_d;
    Buf b[8];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOOdOO:attention_logits", &o[0], &o[1], &o[2], &o[3],
                          &o[4], &o[5], &slope_d, &o[6], &o[7]))
        return NULL;
    static const int nd[8] = {1, 1, 1, 1, 2, 1, 1, 1};
    static const char *const names[8] = {"a_dst", "a_src", "src", "dst", "edge_attr", "att",
                                         "logit", "ptr"};
    if (get_all(o, b, 8, nd, "ffqqf?f?FQ", names) < 0)
        return NULL;
    const Py_ssize_t nt = b[0].v.shape[0], ns = b[1].v.shape[0], E = b[2].v.shape[0];
    const Py_ssize_t D = b[4].held ? b[4].v.shape[1] : 0;
    if (b[3].v.shape[0] != E || b[6].v.shape[0] != E || b[7].v.shape[0] != nt + 1
        || b[4].held != b[5].held || (b[4].held && (b[4].v.shape[0] != E || D > 4
                                                    || b[5].v.shape[0] != D)))
        return refuse(b, 8, "attention_logits: a_dst [N_t], a_src [N_s], src / dst / logit [E], "
                            "edge_attr [E, D <= 4] and att [D] (or both None), ptr [N_t + 1]");
    const float *ad = b[0].v.buf, *as = b[1].v.buf, *ea = b[4].held ? b[4].v.buf : NULL;
    const float *att = b[5].held ? b[5].v.buf : NULL;
    const int64_t *src = b[2].v.buf, *dst = b[3].v.buf;
    float *logit = b[6].v.buf;
    int64_t *ptr = b[7].v.buf;
    const float slope = (float)slope_d;
    int ok = E > 0 && nt > 0 && dst[0] == 0 && dst[E - 1] == nt - 1 && in_range(src, E, ns);
    Py_BEGIN_ALLOW_THREADS
    /* sorted targets, each with an edge: steps of 0 or 1 from 0 to N_t - 1 */
    for (Py_ssize_t e = 1; ok && e < E; e++)
        ok = dst[e] - dst[e - 1] == 0 || dst[e] - dst[e - 1] == 1;
    if (ok) {
        ptr[0] = 0;
        for (Py_ssize_t e = 0; e < E; e++) {
            if (e + 1 == E || dst[e + 1] != dst[e])
                ptr[dst[e] + 1] = e + 1;
            float l = ad[dst[e]] + as[src[e]];
            if (ea != NULL) {
                float term = ea[e * D] * att[0];
                for (Py_ssize_t k = 1; k < D; k++)
                    term = term + ea[e * D + k] * att[k];
                l = l + term;
            }
            logit[e] = l > 0.0f ? l : l * slope;
            ok &= isfinite(logit[e]) != 0;
        }
    }
    for (Py_ssize_t t = 0; ok && t < nt; t++) {
        float peak = logit[ptr[t]];
        for (int64_t e = ptr[t] + 1; e < ptr[t + 1]; e++)
            peak = logit[e] > peak ? logit[e] : peak;
        for (int64_t e = ptr[t]; e < ptr[t + 1]; e++)
            logit[e] = logit[e] - peak;
    }
    Py_END_ALLOW_THREADS
    release(b, 8);
    return PyBool_FromLong(ok);
}

static PyObject *attention_weights_py(PyObject *self, PyObject *args)
{
    PyObject *o[4];
    Buf b[4];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOO:attention_weights", &o[0], &o[1], &o[2], &o[3]))
        return NULL;
    static const int nd[4] = {1, 1, 2, 2};
    static const char *const names[4] = {"ex", "ptr", "edge_attr", "agg"};
    if (get_all(o, b, 4, nd, "FQf?F?", names) < 0)
        return NULL;
    const Py_ssize_t E = b[0].v.shape[0], nt = b[1].v.shape[0] - 1;
    const Py_ssize_t D = b[2].held ? b[2].v.shape[1] : 0;
    const int64_t *ptr = b[1].v.buf;
    int ok = nt >= 0 && b[2].held == b[3].held
             && (!b[2].held || (b[2].v.shape[0] == E && b[3].v.shape[0] == nt
                                && b[3].v.shape[1] == D));
    for (Py_ssize_t t = 0; ok && t < nt; t++)
        ok = ptr[t] <= ptr[t + 1];
    if (!ok || (nt >= 0 && (ptr[0] != 0 || ptr[nt] != E)))
        return refuse(b, 4, "attention_weights: ex [E], ptr [N_t + 1] from 0 to E, edge_attr "
                            "[E, D] and agg [N_t, D] (or both None)");
    float *ex = b[0].v.buf, *agg = b[3].held ? b[3].v.buf : NULL;
    const float *ea = b[2].held ? b[2].v.buf : NULL;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t t = 0; t < nt; t++) {
        float sum = 0.0f;
        for (int64_t e = ptr[t]; e < ptr[t + 1]; e++)
            sum = sum + ex[e];
        sum = sum + 1e-16f;
        for (int64_t e = ptr[t]; e < ptr[t + 1]; e++)
            ex[e] = ex[e] / sum;
        if (agg != NULL)
            for (Py_ssize_t k = 0; k < D; k++) {
                float a = 0.0f;
                for (int64_t e = ptr[t]; e < ptr[t + 1]; e++)
                    a = a + ea[e * D + k] * ex[e];
                agg[t * D + k] = a;
            }
    }
    Py_END_ALLOW_THREADS
    release(b, 4);
    Py_RETURN_NONE;
}

/* ------------------------------------------------------------ LQR input */
static PyObject *lqr_columns_py(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    double dt_d;
    int fused;
    Buf b[6];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOdpO:lqr_columns", &o[0], &o[1], &o[2], &o[3], &o[4],
                          &dt_d, &fused, &o[5]))
        return NULL;
    static const int nd[6] = {2, 2, 1, 3, 1, 2};
    static const char *const names[6] = {"current", "previous", "has_prev", "plan", "speed",
                                         "cols"};
    if (get_all(o, b, 6, nd, "ffbff?F", names) < 0)
        return NULL;
    const Py_ssize_t n = b[0].v.shape[0], T = b[3].v.shape[1];
    if (b[0].v.shape[1] != 2 || b[1].v.shape[0] != n || b[1].v.shape[1] != 2
        || b[2].v.shape[0] != n || b[3].v.shape[0] != n || b[3].v.shape[2] != 2 || T < 1
        || (b[4].held && b[4].v.shape[0] != n) || b[5].v.shape[0] != T + 2
        || b[5].v.shape[1] != 2 * n)
        return refuse(b, 6, "lqr_columns: current / previous [N, 2], has_prev [N], plan "
                            "[N, n >= 1, 2], speed [N] or None, cols [n + 2, 2 N]");
    const float *cur = b[0].v.buf, *prev = b[1].v.buf, *plan = b[3].v.buf;
    const float *speed = b[4].held ? b[4].v.buf : NULL;
    const uint8_t *has = b[2].v.buf;
    float *cols = b[5].v.buf;
    const float dt = (float)dt_d;
    const Py_ssize_t w = 2 * n;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        const float cx = cur[2 * i], cy = cur[2 * i + 1];
        const float *p = plan + 2 * T * i;
        float vx, vy;
        if (has[i]) {
            vx = (cx - prev[2 * i]) / dt;
            vy = (cy - prev[2 * i + 1]) / dt;
        } else {
            const float fx = p[0] - cx, fy = p[1] - cy;
            float nrm = norm2f(fx, fy, fused);
            nrm = nrm < 1e-6f ? 1e-6f : nrm;
            const float spd = speed != NULL ? speed[i] : 0.0f;
            vx = (fx / nrm) * spd;
            vy = (fy / nrm) * spd;
        }
        cols[2 * i] = cx;
        cols[2 * i + 1] = cy;
        cols[w + 2 * i] = vx;
        cols[w + 2 * i + 1] = vy;
        for (Py_ssize_t t = 0; t < T; t++) {
            cols[(t + 2) * w + 2 * i] = p[2 * t];
            cols[(t + 2) * w + 2 * i + 1] = p[2 * t + 1];
        }
    }
    Py_END_ALLOW_THREADS
    release(b, 6);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"lqr_columns", lqr_columns_py, METH_VARARGS,
     "lqr_columns(current, previous, has_prev, plan, speed, dt, fused_norm, cols): the LQR "
     "smoother's input columns with initial_velocity's v0 (see the file's header)."},
    {"attention_logits", attention_logits_py, METH_VARARGS,
     "attention_logits(a_dst, a_src, src, dst, edge_attr, att, slope, logit, ptr) -> bool: "
     "EGATConv's inference logits minus their target's maximum (see the file's header)."},
    {"attention_weights", attention_weights_py, METH_VARARGS,
     "attention_weights(ex, ptr, edge_attr, agg): EGATConv's inference weights from exp'd "
     "logits, in place, and the weighted edge sums (see the file's header)."},
    {"node_inputs", node_inputs_py, METH_VARARGS,
     "node_inputs(past, pmask, ctx, div, log_cols, scale, out, logs) -> bool: node_inputs "
     "but its signed logs (see the file's header)."},
    {"signed_logs", signed_logs_py, METH_VARARGS,
     "signed_logs(ctx, log_cols, logs, out, offset): the signed logs into out (see the "
     "file's header)."},
    {"plan_world", plan_world_py, METH_VARARGS,
     "plan_world(out, d0, d1, past, pmask, eps, origin, heading, scale, cv_residual, world): "
     "GaussianPolicy's sampled (or mean) plan in world coordinates (see the file's header)."},
    {"neighbours", neighbours_py, METH_VARARGS,
     "neighbours(pos, batch, radius, max_neighbors, self_loop, out_src, out_dst) -> E or None: "
     "neighbour_graph's search, the first E edges written (see the file's header)."},
    {"edge_attr", edge_attr_py, METH_VARARGS,
     "edge_attr(origin, heading, src, dst, out): edge_features' arithmetic into out (see the "
     "file's header)."},
    {"arrive", arrive_py, METH_VARARGS,
     "arrive(state, enter_step, slot_start, step, hist, dest, pos_k, act_k, removal_step, "
     "removal_code, xy, start, length, row, prog, goal_threshold, fused_norm, entering, "
     "exited, idx) -> (n_enter, n_idx): the simulator's arrival at a step (see the file's "
     "header)."},
    {"bookkeep", bookkeep_py, METH_VARARGS,
     "bookkeep(idx, new, cur, hist, hist_mask, still, stuck_any, moved, stuck, dt, "
     "stuck_speed, stuck_after, fused_norm): the simulator's move bookkeeping, in place (see "
     "the file's header)."},
    {"norm2", norm2_py, METH_VARARGS,
     "norm2(xy, out, fused_norm): the 2-vector norms of xy [N, 2] float32 into out [N]."},
    {"route_points", route_points_py, METH_VARARGS,
     "route_points(xy, width, edge, start, length, rows, prog, k, out_xy, out_width, out_edge):"
     " RouteArrays.points / waypoints, written into the outputs (see the file's header)."},
    {"advance", advance_py, METH_VARARGS,
     "advance(xy, start, length, rows, prog, pos, moved, route_ds, window, out) -> out: "
     "RouteArrays.advance, written into out (see the file's header)."},
    {"frames", frames_py, METH_VARARGS,
     "frames(past, pmask, fut, fmask, wp, width, dest, light, vtype, origin, heading, "
     "out_past, out_fut, out_ctx, n_types, past_masked, fut_mode): build_scene's frame "
     "features and context, written into the outputs (see the file's header)."},
    {"finite", finite_py, METH_VARARGS,
     "finite(past, pmask, fut, fmask, wp, width, dest, light) -> bool: build_scene's "
     "finiteness test."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_frame_kernel",
    .m_doc = "Compiled scene gathers and step bookkeeping (see the file's header).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__frame_kernel(void) { return PyModule_Create(&module); }
