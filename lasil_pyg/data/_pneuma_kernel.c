/* Compiled decoder of the frame fields of raw pNEUMA lines (optional; see pneuma.py).
 *
 * decode_frames(data, start, end, out, at, bounds, gap_limit) reads the text
 * data[start:end] (everything after the 4th ';' of one line, the line break excluded) as
 * the ';'-separated frame fields, 6 per frame, and stores frame g's field c at
 * out[c, at + g] (out: C-contiguous float64 [6, cap]). It returns (frames,
 * out_of_range, gap), or None when it does not take the line: then nothing is promised
 * about out[:, at:] and the caller hands the line to the Python tiers, which also write
 * the error messages. It takes a line only where the exact per-line parser (_parse_line)
 * gives the same values and no error:
 *
 *   - the tail is trimmed like _parse_tail does: blanks at both ends, one trailing ';'
 *     and the blanks before it (blanks: ' ' and '\t'; any other byte outside the grammar,
 *     control and non-ASCII bytes included, makes it decline: the line then takes the
 *     path it takes without the kernel);
 *   - every field is blanks, [+-]? (digits ('.' digits*)? | '.' digits) ([eE][+-]?digits)?,
 *     blanks (float()'s grammar less nan/inf, underscores and other whitespace);
 *   - a positive multiple of 6 fields, all finite, fitting out, times (field 6 of each
 *     frame) strictly increasing as t[g] - t[g-1] > 0 in float64, like numpy's diff.
 *
 * Numbers are correctly rounded, i.e. bit-identical to float(): with at most 19 digits,
 * a mantissa m <= 2**53 and a decimal exponent |k| <= 22, m and 10**|k| are exact doubles
 * and m * 10**k (or m / 10**-k) is one correctly rounded IEEE operation (Clinger's fast
 * path; short_number reads the common short decimals 8 bytes at a time for it); every
 * other number goes through PyOS_string_to_double, the locale-independent conversion
 * float() itself ends in. The fast path needs double evaluation of double expressions
 * (FLT_EVAL_METHOD 0: SSE2 on x86-64, any AArch64) in the default rounding mode; where
 * FLT_EVAL_METHOD is not 0 every number takes the slow one.
 *
 * out_of_range: some value lies outside bounds (12 float64: 6 lower then 6 upper bounds
 * per column, or None for no check) -- the caller names it with its exact check;
 * gap: some time step exceeds gap_limit (inf for none).
 *
 * decode_fields(data) -> list of float or None: the same field grammar and conversion on
 * ';'-separated fields of any count (for tests).
 */

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD == 0
#define FAST_PATH 1
#else
#define FAST_PATH 0
#endif

/* Short plain decimals (see short_number) are read 8 bytes at a time (SWAR, as the numpy
 * decoders do), which needs little-endian loads and a count-trailing-zeros. */
#if (defined(__GNUC__) || defined(__clang__)) && defined(__BYTE_ORDER__) && \
    __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__
#define SWAR 1
#else
#define SWAR 0
#endif

#define BYTES(x) (UINT64_C(0x0101010101010101) * (x)) /* byte x in all 8 bytes */

#define SLOW_MAX 127 /* longer numbers: the line is left to Python */

static const double POW10[23] = {
    1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
    1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
};

typedef const unsigned char *cptr;

static inline int is_blank(unsigned char c) { return c == ' ' || c == '\t'; }
static inline int is_digit(unsigned char c) { return (unsigned)(c - '0') < 10u; }

/* Exact conversion of the checked number text s..e (PyOS_string_to_double). */
static int slow_number(cptr s, cptr e, double *out)
{
    char text[SLOW_MAX + 1];
    char *stop = NULL;
    size_t n = (size_t)(e - s);
    if (n > SLOW_MAX)
        return -1;
    memcpy(text, s, n);
    text[n] = '\0';
    double v = PyOS_string_to_double(text, &stop, NULL);
    if (v == -1.0 && PyErr_Occurred()) {
        PyErr_Clear();
        return -1;
    }
    if (stop != text + n)
        return -1;
    *out = v;
    return 0;
}

/* One number at *pp (no blank in front); advances *pp past it. 0, or -1: not a number. */
static inline int number(cptr *pp, cptr end, double *out)
{
    cptr p = *pp, s = p;
    int neg = 0;
    if (p < end && (*p == '-' || *p == '+')) {
        neg = *p == '-';
        p++;
    }
    uint64_t m = 0; /* wraps past 19 digits; then unused */
    cptr d = p;
    while (p < end && is_digit(*p))
        m = m * 10u + (uint64_t)(*p++ - '0');
    Py_ssize_t nd = p - d, nf = 0;
    if (p < end && *p == '.') {
        cptr f = ++p;
        while (p < end && is_digit(*p))
            m = m * 10u + (uint64_t)(*p++ - '0');
        nf = p - f;
        nd += nf;
    }
    if (nd == 0)
        return -1;
    Py_ssize_t k = -nf;
    if (p < end && (*p == 'e' || *p == 'E')) {
        p++;
        int eneg = 0;
        if (p < end && (*p == '-' || *p == '+')) {
            eneg = *p == '-';
            p++;
        }
        cptr x = p;
        Py_ssize_t ex = 0;
        while (p < end && is_digit(*p)) {
            if (ex < 100000)
                ex = ex * 10 + (*p - '0');
            p++;
        }
        if (p == x)
            return -1;
        k += eneg ? -ex : ex;
    }
    *pp = p;
    if (FAST_PATH && nd <= 19 && m <= (UINT64_C(1) << 53) && k >= -22 && k <= 22) {
        double v = (double)m;
        v = k < 0 ? v / POW10[-k] : v * POW10[k];
        *out = neg ? -v : v;
        return 0;
    }
    return slow_number(s, p, out);
}

#if SWAR && FAST_PATH
/* Number of leading bytes of w that are ASCII digits (0..8). */
static inline int digit_run(uint64_t w)
{
    uint64_t t = w ^ BYTES(0x30); /* a digit byte becomes 0..9 */
    /* bit 7 of a byte: set iff not a digit (the low 7 bits + 0x76 cannot carry out) */
    uint64_t non = (((t & BYTES(0x7F)) + BYTES(0x76)) | t) & BYTES(0x80);
    return non ? __builtin_ctzll(non) >> 3 : 8;
}

/* Value of the first n (1..8) digit bytes of w (the first one the most significant). */
static inline uint64_t digits_value(uint64_t w, int n)
{
    uint64_t v = (w & BYTES(0x0F)) << (8 * (8 - n)); /* leading zeros in the low bytes */
    v = (v * 2561) >> 8;
    v = ((v & UINT64_C(0x00FF00FF00FF00FF)) * 6553601) >> 16;
    return ((v & UINT64_C(0x0000FFFF0000FFFF)) * UINT64_C(42949672960001)) >> 32;
}

/* number() for the common short decimals, "-"? digit{0,7} ("." digit*)? with at most 8
 * digits in all (every field of the real files), 8 bytes at a time: the integer digits
 * and, moved down one byte over the dot, the fraction digits make one word of digits,
 * m < 10**8 exactly, and m / 10**decimals is one correctly rounded division. Any other
 * text (and the last bytes of the buffer, which ends at limit) goes to number(). */
static inline int short_number(cptr *pp, cptr end, cptr limit, double *out)
{
    cptr p = *pp;
    int neg = 0;
    if (limit - p < 17)
        return number(pp, end, out);
    if (*p == '-') {
        neg = 1;
        p++;
    }
    uint64_t w;
    memcpy(&w, p, 8);
    int ni = digit_run(w), n = ni, nf = 0;
    if (ni == 8)
        return number(pp, end, out);
    if (p[ni] == '.') {
        /* the integer digits, then the fraction's moved down by one byte over the dot */
        uint64_t w1, low = ni ? ~UINT64_C(0) >> (64 - 8 * ni) : 0;
        memcpy(&w1, p + 1, 8);
        w = (w & low) | (w1 & ~low);
        n = digit_run(w);
        if (n == 8 && is_digit(p[9]))
            return number(pp, end, out);
        nf = n - ni;
        p += 1;
    }
    p += n;
    if (n == 0 || p > end || (p < end && (*p | 0x20) == 'e'))
        return number(pp, end, out);
    *pp = p;
    double v = (double)(int64_t)digits_value(w, n) / POW10[nf];
    *out = neg ? -v : v;
    return 0;
}
#else
#define short_number(pp, end, limit, out) number(pp, end, out)
#endif

/* The trimmed tail s..*e, as _parse_tail trims it: blanks, one trailing ';', blanks. */
static cptr trim_tail(cptr s, cptr e)
{
    while (e > s && is_blank(e[-1]))
        e--;
    if (e > s && e[-1] == ';') {
        e--;
        while (e > s && is_blank(e[-1]))
            e--;
    }
    return e;
}

typedef struct {
    double *out;           /* [ncol, cap] */
    Py_ssize_t cap, at;    /* row length; first column written */
    int ncol;              /* 6: frames; 1: any number of fields (decode_fields) */
    const double *lo, *hi; /* [6] bounds per column (frames only) */
    double gap_limit;      /* frames only */
    /* results */
    Py_ssize_t n;          /* columns filled */
    int out_of_range, gap;
} Sink;

/* One field at *p: blanks, a number, blanks; *p is left at the byte after them. */
static inline int field(cptr *p, cptr e, cptr limit, double *v)
{
    cptr q = *p;
    while (q < e && is_blank(*q))
        q++;
    if (short_number(&q, e, limit, v) < 0 || !isfinite(*v))
        return -1;
    while (q < e && is_blank(*q))
        q++;
    *p = q;
    return 0;
}

/* Fields of p..e (trimmed) into the sink; 0, or -1: the line is not taken. The buffer
 * holding them ends at limit (bytes up to there may be read, those after e are ignored). */
static int decode(cptr p, cptr e, cptr limit, Sink *k)
{
    double *out = k->out;
    const Py_ssize_t cap = k->cap;
    const double *lo = k->lo, *hi = k->hi;
    Py_ssize_t g = k->at;
    int oor = 0, gap = 0;
    double prev = 0.0;
    if (p == e)
        return -1;
    if (k->ncol == 1) {
        for (;; g++) {
            if (g >= cap || field(&p, e, limit, &out[g]) < 0)
                return -1;
            if (p == e)
                break;
            if (*p++ != ';')
                return -1;
        }
        k->n = g + 1 - k->at;
        return 0;
    }
    for (;; g++) {
        if (g >= cap)
            return -1;
        for (int c = 0; c < 6; c++) {
            double v;
            if (field(&p, e, limit, &v) < 0)
                return -1;
            out[c * cap + g] = v;
            oor |= !(v >= lo[c] && v <= hi[c]);
            if (c == 5) {
                double step = v - prev;
                if (g > k->at) {
                    if (!(step > 0.0))
                        return -1;
                    gap |= step > k->gap_limit;
                }
                prev = v;
                if (p == e)
                    goto done;
            } else if (p == e) {
                return -1; /* a group cut short */
            }
            if (*p++ != ';')
                return -1;
        }
    }
done:
    k->n = g + 1 - k->at;
    k->out_of_range = oor;
    k->gap = gap;
    return 0;
}

static PyObject *decode_frames(PyObject *self, PyObject *args)
{
    PyObject *data, *outobj, *bounds;
    Py_ssize_t start, end, at;
    double gap_limit, lim[12];
    Py_buffer text, outbuf;
    (void)self;
    if (!PyArg_ParseTuple(args, "OnnOnOd:decode_frames", &data, &start, &end, &outobj, &at,
                          &bounds, &gap_limit))
        return NULL;
    for (int c = 0; c < 6; c++) { /* no bounds: every finite value is inside */
        lim[c] = -INFINITY;
        lim[c + 6] = INFINITY;
    }
    if (bounds != Py_None) {
        Py_buffer b;
        if (PyObject_GetBuffer(bounds, &b, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0)
            return NULL;
        int ok = b.len == (Py_ssize_t)sizeof(lim) && b.itemsize == 8 && b.format != NULL &&
                 strcmp(b.format, "d") == 0;
        if (ok)
            memcpy(lim, b.buf, sizeof(lim));
        PyBuffer_Release(&b);
        if (!ok) {
            PyErr_SetString(PyExc_ValueError, "bounds must be 12 float64 (or None)");
            return NULL;
        }
    }
    if (PyObject_GetBuffer(data, &text, PyBUF_SIMPLE) < 0)
        return NULL;
    if (PyObject_GetBuffer(outobj, &outbuf,
                           PyBUF_WRITABLE | PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&text);
        return NULL;
    }
    PyObject *result = NULL;
    if (outbuf.ndim != 2 || outbuf.shape[0] != 6 || outbuf.itemsize != 8 ||
        outbuf.format == NULL || strcmp(outbuf.format, "d") != 0) {
        PyErr_SetString(PyExc_ValueError, "out must be a C-contiguous float64 [6, n] array");
    } else if (start < 0 || end < start || end > text.len || at < 0) {
        PyErr_SetString(PyExc_ValueError, "decode_frames: range outside the data");
    } else {
        Sink k = {(double *)outbuf.buf, outbuf.shape[1], at, 6, lim, lim + 6, gap_limit,
                  0, 0, 0};
        cptr s = (cptr)text.buf + start;
        if (decode(s, trim_tail(s, (cptr)text.buf + end), (cptr)text.buf + text.len, &k) == 0)
            result = Py_BuildValue("(nNN)", k.n, PyBool_FromLong(k.out_of_range),
                                   PyBool_FromLong(k.gap));
        else
            result = Py_NewRef(Py_None);
    }
    PyBuffer_Release(&outbuf);
    PyBuffer_Release(&text);
    return result;
}

static PyObject *decode_fields(PyObject *self, PyObject *data)
{
    Py_buffer text;
    (void)self;
    if (PyObject_GetBuffer(data, &text, PyBUF_SIMPLE) < 0)
        return NULL;
    cptr s = (cptr)text.buf, e = s + text.len;
    Py_ssize_t n = 1;
    for (cptr p = s; p < e; p++)
        n += *p == ';';
    double *vals = PyMem_Malloc((size_t)n * sizeof(double));
    PyObject *result = NULL;
    if (vals == NULL) {
        PyErr_NoMemory();
    } else {
        Sink k = {vals, n, 0, 1, NULL, NULL, INFINITY, 0, 0, 0};
        if (decode(s, trim_tail(s, e), e, &k) == 0) {
            result = PyList_New(k.n);
            for (Py_ssize_t i = 0; result != NULL && i < k.n; i++) {
                PyObject *f = PyFloat_FromDouble(vals[i]);
                if (f == NULL)
                    Py_CLEAR(result);
                else
                    PyList_SET_ITEM(result, i, f);
            }
        } else {
            result = Py_NewRef(Py_None);
        }
        PyMem_Free(vals);
    }
    PyBuffer_Release(&text);
    return result;
}

static PyMethodDef methods[] = {
    {"decode_frames", decode_frames, METH_VARARGS,
     "decode_frames(data, start, end, out, at, bounds, gap_limit) -> (frames, out_of_range, "
     "gap) or None: the frame fields of one raw pNEUMA line into out[:, at:]."},
    {"decode_fields", decode_fields, METH_O,
     "decode_fields(data) -> list of float, or None if some field is not taken."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT,
    .m_name = "_pneuma_kernel",
    .m_doc = "Compiled decoder of raw pNEUMA frame fields (see lasil_pyg.data.pneuma).",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__pneuma_kernel(void) { return PyModule_Create(&module); }
