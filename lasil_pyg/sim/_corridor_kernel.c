/* Compiled route-corridor projection (optional; see lasil_pyg/sim/postprocess.py).
 *
 * project(points, centre, width, out, inset, fused_norm) computes what the torch path of
 * project_to_corridor computes, for C-contiguous float32 or float64 buffers (all of one
 * type): points [N, K, 2], centre [N, C, 2] (C >= 2), width [N, C], out [N, K, 2] (may
 * not overlap the inputs). Per agent, segment s runs from a = centre[s] to centre[s + 1],
 * ab = centre[s + 1] - a, len2 = max(ab.x * ab.x + ab.y * ab.y, 1e-12); per point p:
 *
 *   - the nearest segment: t = clamp(((p.x - a.x) * ab.x + (p.y - a.y) * ab.y) / len2,
 *     0, 1), foot f = a + t ab, d = (p.x - f.x)^2 + (p.y - f.y)^2; the first segment of
 *     least d, or the first whose d is NaN (what torch's min(dim=-1).indices returns);
 *   - on it: q = a + t ab, half = (w[s] + t (w[s + 1] - w[s])) / 2, off = p - q,
 *     dist = |off|, limit = max(half - inset, 0), and
 *     out = q + off * (dist > half ? limit / max(dist, 1e-12) : 1).
 *
 * Bit-identical to the torch path: every operation is one IEEE operation of the buffers'
 * type, rounded, in the order and grouping the torch ops use (clamps keep NaN and -0.0
 * like ATen's: x < lo ? lo : x). So no contraction into FMA (setup.py passes
 * -ffp-contract=off; GCC ignores the STDC pragma), no -ffast-math, and FLT_EVAL_METHOD 0
 * (float expressions evaluated in float: SSE2 on x86-64, any AArch64), else it does not
 * build and the torch path runs. (setup.py's -fno-trapping-math and -fno-math-errno
 * change no value: they let the compiler turn the clamps into selects and inline sqrt.) The one operation whose rounding depends on how ATen was
 * dispatched is the 2-vector norm: its vectorised CPU kernels (AVX2, AVX512) accumulate
 * the squares as fma(y, y, x * x), the scalar (DEFAULT) one as x * x + y * y.
 * fused_norm picks the first (1) or the second (0); postprocess.py checks once per dtype
 * which one its torch path agrees with (and uses neither if none does).
 *
 * The search runs W points of one agent at a time (its K points in lanes, padded to a
 * multiple of W), each lane keeping its running least d over the segments in order (so
 * the first of least), in GCC/Clang vector extensions of 16 bytes, whose lane-wise
 * operations round like the scalar ones; on x86-64 built for AVX2 (VEX encoding) and the
 * SSE2 baseline, picked when the module loads. Where some d is NaN, and with other
 * compilers, the plain C loops search instead (they return the first NaN's index).
 * The rest (foot, width, clamp) is scalar C, per point.
 *
 * project(..., scalar=True) runs the search in plain C everywhere (for tests). The GIL is
 * released while it runs.
 */

#ifndef T /* the module (the type-generic part is at the end) */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <string.h>

#if !defined(FLT_EVAL_METHOD) || FLT_EVAL_METHOD != 0
#error "the corridor kernel needs FLT_EVAL_METHOD 0 (the torch path is used without it)"
#endif
#ifdef __FAST_MATH__
#error "the corridor kernel must not be built with -ffast-math (bit-identity)"
#endif
#ifdef __clang__
#pragma clang fp contract(off)
#elif !defined(__GNUC__) /* GCC: -ffp-contract=off (setup.py) */
#pragma STDC FP_CONTRACT OFF
#endif

#if defined(__GNUC__) || defined(__clang__)
#define VECTORS 1
#include <stdint.h>
typedef float vf32 __attribute__((vector_size(16)));
typedef int32_t vi32 __attribute__((vector_size(16)));
typedef double vf64 __attribute__((vector_size(16)));
typedef int64_t vi64 __attribute__((vector_size(16)));
#define NOINLINE __attribute__((noinline))
#define INLINE inline __attribute__((always_inline)) /* into each clone, in its ISA */
#if defined(__x86_64__) && defined(__ELF__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define CLONES __attribute__((target_clones("avx2", "default")))
#endif
#endif
#else
#define VECTORS 0
#define NOINLINE
#define INLINE inline
#endif
#ifndef CLONES
#define CLONES
#endif
#define KMAX 64 /* points per agent searched in one pass over its segments */

/* The type-generic part, compiled once per element type: this file includes itself with
 * T (the type), SFX (the name suffix), SQRT and FMA (its functions), W lanes of vectors VT
 * (values) and VI (same-size integers IT: masks and indices), LANES(x) (W times x)
 * defined. */
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define T float
#define SFX _f32
#define SQRT sqrtf
#define FMA fmaf
#define VT vf32
#define VI vi32
#define IT int32_t
#define W 4
#define LANES(x) {x, x, x, x}
#include "_corridor_kernel.c"
#undef T
#undef SFX
#undef SQRT
#undef FMA
#undef VT
#undef VI
#undef IT
#undef W
#undef LANES
#define T double
#define SFX _f64
#define SQRT sqrt
#define FMA fma
#define VT vf64
#define VI vi64
#define IT int64_t
#define W 2
#define LANES(x) {x, x}
#include "_corridor_kernel.c"

/* A C-contiguous buffer of ndim dimensions, format 'f' or 'd'; 0 or -1 (error set). */
static int get_view(PyObject *obj, Py_buffer *view, int ndim, int writable, const char *name)
{
    int flags = PyBUF_FORMAT | PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0)
        return -1;
    const char *f = view->format;
    if (f != NULL && (f[0] == '<' || f[0] == '=' || f[0] == '@'))
        f++;
    if (view->ndim != ndim || f == NULL || f[1] != '\0' ||
        !((f[0] == 'f' && view->itemsize == 4) || (f[0] == 'd' && view->itemsize == 8))) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous float32 or float64 array "
                     "of %d dimensions", name, ndim);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *project(PyObject *self, PyObject *args)
{
    PyObject *objs[4];
    double inset;
    int fused, scalar = 0;
    Py_buffer v[4];
    static const char *names[4] = {"points", "centre", "width", "out"};
    static const int ndims[4] = {3, 3, 2, 3};
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOdp|p:project", &objs[0], &objs[1], &objs[2], &objs[3],
                          &inset, &fused, &scalar))
        return NULL;
    int got = 0;
    for (; got < 4; got++)
        if (get_view(objs[got], &v[got], ndims[got], got == 3, names[got]) < 0)
            break;
    PyObject *result = NULL;
    if (got == 4) {
        Py_ssize_t n = v[0].shape[0], k = v[0].shape[1], c = v[1].shape[1];
        Py_ssize_t item = v[0].itemsize;
        int same = v[1].itemsize == item && v[2].itemsize == item && v[3].itemsize == item;
        if (!same || v[0].shape[2] != 2 || v[1].shape[0] != n || v[1].shape[2] != 2 ||
            v[2].shape[0] != n || v[2].shape[1] != c || v[3].shape[0] != n ||
            v[3].shape[1] != k || v[3].shape[2] != 2 || c < 2 || c > 0x7fff0000) {
            PyErr_SetString(PyExc_ValueError, "project: points [N, K, 2], centre [N, C, 2] "
                            "(C >= 2), width [N, C], out [N, K, 2], all of one dtype");
        } else {
            /* 5 [S] segment planes, 2 [KMAX] point planes, [KMAX] indices, [S] distances */
            void *work = PyMem_RawMalloc((size_t)(6 * (c - 1) + 3 * KMAX) * 8);
            if (work == NULL) {
                PyErr_NoMemory();
            } else {
                Py_BEGIN_ALLOW_THREADS
                if (item == 4)
                    project_f32(v[0].buf, v[1].buf, v[2].buf, v[3].buf, n, k, c, (float)inset,
                                fused, scalar, work);
                else
                    project_f64(v[0].buf, v[1].buf, v[2].buf, v[3].buf, n, k, c, inset,
                                fused, scalar, work);
                Py_END_ALLOW_THREADS
                PyMem_RawFree(work);
                result = Py_NewRef(objs[3]);
            }
        }
    }
    for (int i = 0; i < got; i++)
        PyBuffer_Release(&v[i]);
    return result;
}

static PyMethodDef methods[] = {
    {"project", project, METH_VARARGS,
     "project(points, centre, width, out, inset, fused_norm, scalar=False) -> out: the "
     "route-corridor "
     "projection of project_to_corridor, written into out (scalar: the plain C search)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_corridor_kernel",
    .m_doc = "Compiled route-corridor projection (see lasil_pyg.sim.postprocess).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__corridor_kernel(void) { return PyModule_Create(&module); }

#else /* T defined: the type-generic part */

/* t of point (x, y) on segment s: (p - a) . ab / len2, clamped to [0, 1]. */
static inline T CAT(foot_t, SFX)(T x, T y, const T *ax, const T *ay, const T *abx,
                                 const T *aby, const T *len2, Py_ssize_t s)
{
    const T zero = 0, one = 1;
    T t = (x - ax[s]) * abx[s];
    T u = (y - ay[s]) * aby[s];
    t = (t + u) / len2[s];
    t = t < zero ? zero : t;
    return t > one ? one : t;
}

/* best[j]: the nearest segment of point j < m (px, py): the first of least squared
 * distance d, or the first whose d is NaN (torch's min(dim).indices), in plain C. */
static void CAT(nearest_scalar, SFX)(const T *px, const T *py, Py_ssize_t m, const T *ax,
                                     const T *ay, const T *abx, const T *aby, const T *len2,
                                     Py_ssize_t s_n, T *d, Py_ssize_t *best)
{
    for (Py_ssize_t j = 0; j < m; j++) {
        for (Py_ssize_t s = 0; s < s_n; s++) {
            const T t = CAT(foot_t, SFX)(px[j], py[j], ax, ay, abx, aby, len2, s);
            T fx = t * abx[s], fy = t * aby[s];
            fx = fx + ax[s];
            fy = fy + ay[s];
            T dx = px[j] - fx, dy = py[j] - fy;
            dx = dx * dx;
            dy = dy * dy;
            d[s] = dx + dy;
        }
        Py_ssize_t b = 0;
        T least = d[0];
        for (Py_ssize_t s = 1; s < s_n && least == least; s++) {
            if (!(d[s] >= least)) { /* less, or NaN */
                least = d[s];
                b = s;
            }
        }
        best[j] = b;
    }
}

#if VECTORS
/* (macros, not functions: expanded in each clone, for its ISA) */
#define BCAST(x) ((VT)LANES(x))
#define SELECT(mask, a, b) ((VT)(((VI)(a) & (mask)) | ((VI)(b) & ~(mask)))) /* a where mask */

/* nearest_scalar's result for the m points (m a multiple of W), W at a time: lane by lane
 * the same operations on vectors, a lane taking segment s where its d is less than its
 * least so far. Returns whether some d was NaN: then best is not that result (the caller
 * runs nearest_scalar instead; NaN points are rare). */
static INLINE int CAT(nearest_vec, SFX)(const T *px, const T *py, Py_ssize_t m, const T *ax,
                                        const T *ay, const T *abx, const T *aby,
                                        const T *len2, Py_ssize_t s_n, Py_ssize_t *best)
{
    const VT zero = BCAST(0), one = BCAST(1);
    VI nan = {0};
    for (Py_ssize_t j = 0; j < m; j += W) {
        VT vpx, vpy;
        memcpy(&vpx, px + j, sizeof(VT));
        memcpy(&vpy, py + j, sizeof(VT));
        VT least = BCAST((T)INFINITY);
        VI b = {0}, sv = {0};
        for (Py_ssize_t s = 0; s < s_n; s++, sv += 1) {
            const VT a_x = BCAST(ax[s]), a_y = BCAST(ay[s]);
            const VT b_x = BCAST(abx[s]), b_y = BCAST(aby[s]);
            VT t = (vpx - a_x) * b_x;
            VT u = (vpy - a_y) * b_y;
            t = (t + u) / BCAST(len2[s]);
            t = SELECT(t < zero, zero, t);
            t = SELECT(t > one, one, t);
            VT fx = t * b_x, fy = t * b_y;
            fx = fx + a_x;
            fy = fy + a_y;
            VT dx = vpx - fx, dy = vpy - fy;
            dx = dx * dx;
            dy = dy * dy;
            const VT d = dx + dy;
            nan |= d != d;
            const VI take = d < least;
            least = SELECT(take, d, least);
            b = (take & sv) | (~take & b);
        }
        for (int l = 0; l < W; l++)
            best[j + l] = (Py_ssize_t)b[l];
    }
    int any = 0;
    for (int l = 0; l < W; l++)
        any |= nan[l] != 0;
    return any;
}
#undef BCAST
#undef SELECT
#endif

CLONES NOINLINE static void CAT(project, SFX)(const T *restrict pts, const T *restrict cen,
                                              const T *restrict wid, T *restrict out,
                                              Py_ssize_t n, Py_ssize_t k, Py_ssize_t c,
                                              T inset, int fused, int scalar, void *work)
{
    const Py_ssize_t s_n = c - 1;
    T *ax = work, *ay = ax + s_n, *abx = ay + s_n, *aby = abx + s_n, *len2 = aby + s_n;
    T *d = len2 + s_n, *px = d + s_n, *py = px + KMAX;
    Py_ssize_t *best = (Py_ssize_t *)(void *)(py + KMAX);
    const T zero = 0, one = 1, two = 2, eps = (T)1e-12;
    (void)scalar;
    for (Py_ssize_t i = 0; i < n; i++) {
        const T *ci = cen + i * c * 2, *wi = wid + i * c;
        for (Py_ssize_t s = 0; s < s_n; s++) { /* the segments, as [S] planes */
            T x0 = ci[2 * s], y0 = ci[2 * s + 1];
            T bx = ci[2 * s + 2] - x0, by = ci[2 * s + 3] - y0;
            T xx = bx * bx, yy = by * by;
            T l2 = xx + yy;
            ax[s] = x0;
            ay[s] = y0;
            abx[s] = bx;
            aby[s] = by;
            len2[s] = l2 < eps ? eps : l2;
        }
        for (Py_ssize_t j0 = 0; j0 < k; j0 += KMAX) { /* KMAX points at a time */
            const Py_ssize_t m = k - j0 < KMAX ? k - j0 : KMAX;
            const T *p = pts + (i * k + j0) * 2;
            T *o = out + (i * k + j0) * 2;
            for (Py_ssize_t j = 0; j < m; j++) { /* as [m] planes */
                px[j] = p[2 * j];
                py[j] = p[2 * j + 1];
            }
            int plain = 1; /* the plain C search */
#if VECTORS
            if (!scalar) {
                const Py_ssize_t m_pad = (m + W - 1) / W * W; /* pad lanes: unused */
                for (Py_ssize_t j = m; j < m_pad; j++)
                    px[j] = py[j] = zero;
                plain = CAT(nearest_vec, SFX)(px, py, m_pad, ax, ay, abx, aby, len2, s_n, best);
            }
#endif
            if (plain)
                CAT(nearest_scalar, SFX)(px, py, m, ax, ay, abx, aby, len2, s_n, d, best);
            for (Py_ssize_t j = 0; j < m; j++) {
                /* the chosen segment's foot and half width, then the clamp */
                const Py_ssize_t b = best[j];
                const T t = CAT(foot_t, SFX)(px[j], py[j], ax, ay, abx, aby, len2, b);
                T qx = t * abx[b], qy = t * aby[b];
                qx = ax[b] + qx;
                qy = ay[b] + qy;
                T dw = wi[b + 1] - wi[b];
                dw = t * dw;
                T half = wi[b] + dw;
                half = half / two;
                T ox = px[j] - qx, oy = py[j] - qy;
                T ox2 = ox * ox, dist;
                if (fused) {
                    dist = FMA(oy, oy, ox2);
                } else {
                    T oy2 = oy * oy;
                    dist = ox2 + oy2;
                }
                dist = SQRT(dist);
                T limit = half - inset;
                limit = limit < zero ? zero : limit;
                T scale = one;
                if (dist > half) {
                    T den = dist < eps ? eps : dist;
                    scale = limit / den;
                }
                ox = ox * scale;
                oy = oy * scale;
                o[2 * j] = qx + ox;
                o[2 * j + 1] = qy + oy;
            }
        }
    }
}

#endif
