/* The element-wise steps of the log1p3 presets after torch's log1p, fused into one pass per channel pair.
 *
 * Each function reads and writes C-contiguous float32 buffers of one image's pixels (or a piece of them) and does,
 * element by element, the same IEEE float32 operations in the same order as the numpy steps they replace
 * (data/log1p3_cpu.py): a division, a clip, a subtraction and a division for the normalisation, each rounded to
 * float32. Built with -ffp-contract=off, so no multiply-add is fused and every element keeps its bits; the tests
 * compare every bit with the op sequences, with and without this module.
 *
 * defm_logs(L, c0, c1, k0, k1, m0, s0, m1, s1, normalize) -> (min L, max L)
 *   c0 = L / k0, c1 = clamp(L / k1, 0, 1), each then (x - m) / s when normalize.
 * paper_logs(L, c1, c2, k1, k2, m1, s1, m2, s2, normalize) -> (min of L over L > 0 or +inf, max L)
 *   c1 = L / k1, c2 = L / k2, each then (x - m) / s when normalize.
 * positive_min(x) -> the least x > 0, or +inf.
 * min_max_channel(x, lo, span, floor, zero, m, s, normalize): in place, x = (x - lo) / span, with
 *   x = max(x, lo) first when floor, x = 0 instead when zero, then (x - m) / s when normalize.
 *
 * clamp and max follow torch's clamp (std::max, std::min): a -0.0 stays -0.0 against a bound of +0.0. The minima
 * and maxima are exact values, but where +0.0 and -0.0 both occur either may be returned (the caller decides).
 * On x86-64 CPUs with AVX2 the loops run 8 elements at a time (chosen when the module loads); elsewhere, and for
 * the last few elements, one at a time, with the same operations.
 * Optional: without a C compiler the package installs without it and the numpy steps run instead. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define WIDE 1
#define AVX2 __attribute__((target("avx2")))
static int have_avx2 = 0;
#define WIDE_LOOPS have_avx2
#else
#define WIDE_LOOPS 0
#endif

/* ------------------------------------------------------------------------------------------------ the steps */

typedef struct {
    float k0, k1, m0, s0, m1, s1;
    int normalize;
} Logs;

/* defm: c0 = L / k0, c1 = clamp(L / k1, 0, 1), normalised; the min and max of L. Elements [from, n). */
static void defm_one(const float *restrict L, float *restrict c0, float *restrict c1, Py_ssize_t from,
                     Py_ssize_t n, const Logs *p, float *lo, float *hi) {
    for (Py_ssize_t i = from; i < n; i++) {
        const float l = L[i];
        float x0 = l / p->k0, x1 = l / p->k1;
        x1 = x1 < 0.0f ? 0.0f : x1;
        x1 = 1.0f < x1 ? 1.0f : x1;
        if (p->normalize) {
            x0 = (x0 - p->m0) / p->s0;
            x1 = (x1 - p->m1) / p->s1;
        }
        c0[i] = x0;
        c1[i] = x1;
        *lo = l < *lo ? l : *lo;
        *hi = l > *hi ? l : *hi;
    }
}

/* paper: c1 = L / k0, c2 = L / k1, normalised; the least positive L and the max of L. */
static void paper_one(const float *restrict L, float *restrict c1, float *restrict c2, Py_ssize_t from,
                      Py_ssize_t n, const Logs *p, float *lo, float *hi) {
    for (Py_ssize_t i = from; i < n; i++) {
        const float l = L[i];
        float x1 = l / p->k0, x2 = l / p->k1;
        if (p->normalize) {
            x1 = (x1 - p->m0) / p->s0;
            x2 = (x2 - p->m1) / p->s1;
        }
        c1[i] = x1;
        c2[i] = x2;
        *lo = (l > 0.0f && l < *lo) ? l : *lo;
        *hi = l > *hi ? l : *hi;
    }
}

typedef struct {
    float lo, span, m, s;
    int floor, zero, normalize;
} MinMax;

static void min_max_one(float *x, Py_ssize_t from, Py_ssize_t n, const MinMax *p) {
    for (Py_ssize_t i = from; i < n; i++) {
        float v = x[i];
        if (p->floor)
            v = v < p->lo ? p->lo : v;
        v = p->zero ? 0.0f : (v - p->lo) / p->span;
        if (p->normalize)
            v = (v - p->m) / p->s;
        x[i] = v;
    }
}

#ifdef WIDE
AVX2 static float least(__m256 v) {
    float a[8];
    _mm256_storeu_ps(a, v);
    float r = a[0];
    for (int i = 1; i < 8; i++)
        r = a[i] < r ? a[i] : r;
    return r;
}

AVX2 static float most(__m256 v) {
    float a[8];
    _mm256_storeu_ps(a, v);
    float r = a[0];
    for (int i = 1; i < 8; i++)
        r = a[i] > r ? a[i] : r;
    return r;
}

/* x < bound ? bound : x, and bound < x ? bound : x, lane by lane (torch's clamp) */
#define RAISE(x, b) _mm256_blendv_ps((x), (b), _mm256_cmp_ps((x), (b), _CMP_LT_OQ))
#define LOWER(x, b) _mm256_blendv_ps((x), (b), _mm256_cmp_ps((b), (x), _CMP_LT_OQ))

AVX2 static Py_ssize_t defm_wide(const float *restrict L, float *restrict c0, float *restrict c1, Py_ssize_t n,
                                 const Logs *p, float *lo, float *hi) {
    const __m256 k0 = _mm256_set1_ps(p->k0), k1 = _mm256_set1_ps(p->k1), m0 = _mm256_set1_ps(p->m0),
                 s0 = _mm256_set1_ps(p->s0), m1 = _mm256_set1_ps(p->m1), s1 = _mm256_set1_ps(p->s1),
                 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
    __m256 vlo = _mm256_set1_ps(*lo), vhi = _mm256_set1_ps(*hi);
    Py_ssize_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 l = _mm256_loadu_ps(L + i);
        __m256 x0 = _mm256_div_ps(l, k0), x1 = _mm256_div_ps(l, k1);
        x1 = LOWER(RAISE(x1, zero), one);
        if (p->normalize) {
            x0 = _mm256_div_ps(_mm256_sub_ps(x0, m0), s0);
            x1 = _mm256_div_ps(_mm256_sub_ps(x1, m1), s1);
        }
        _mm256_storeu_ps(c0 + i, x0);
        _mm256_storeu_ps(c1 + i, x1);
        vlo = _mm256_min_ps(vlo, l);
        vhi = _mm256_max_ps(vhi, l);
    }
    *lo = least(vlo);
    *hi = most(vhi);
    return i;
}

AVX2 static Py_ssize_t paper_wide(const float *restrict L, float *restrict c1, float *restrict c2, Py_ssize_t n,
                                  const Logs *p, float *lo, float *hi) {
    const __m256 k0 = _mm256_set1_ps(p->k0), k1 = _mm256_set1_ps(p->k1), m0 = _mm256_set1_ps(p->m0),
                 s0 = _mm256_set1_ps(p->s0), m1 = _mm256_set1_ps(p->m1), s1 = _mm256_set1_ps(p->s1),
                 zero = _mm256_setzero_ps(), inf = _mm256_set1_ps(INFINITY);
    __m256 vlo = _mm256_set1_ps(*lo), vhi = _mm256_set1_ps(*hi);
    Py_ssize_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 l = _mm256_loadu_ps(L + i);
        __m256 x1 = _mm256_div_ps(l, k0), x2 = _mm256_div_ps(l, k1);
        if (p->normalize) {
            x1 = _mm256_div_ps(_mm256_sub_ps(x1, m0), s0);
            x2 = _mm256_div_ps(_mm256_sub_ps(x2, m1), s1);
        }
        _mm256_storeu_ps(c1 + i, x1);
        _mm256_storeu_ps(c2 + i, x2);
        vlo = _mm256_min_ps(vlo, _mm256_blendv_ps(inf, l, _mm256_cmp_ps(l, zero, _CMP_GT_OQ)));
        vhi = _mm256_max_ps(vhi, l);
    }
    *lo = least(vlo);
    *hi = most(vhi);
    return i;
}

AVX2 static Py_ssize_t positive_min_wide(const float *x, Py_ssize_t n, float *lo) {
    const __m256 zero = _mm256_setzero_ps(), inf = _mm256_set1_ps(INFINITY);
    __m256 vlo = _mm256_set1_ps(*lo);
    Py_ssize_t i = 0;
    for (; i + 8 <= n; i += 8) {
        const __m256 v = _mm256_loadu_ps(x + i);
        vlo = _mm256_min_ps(vlo, _mm256_blendv_ps(inf, v, _mm256_cmp_ps(v, zero, _CMP_GT_OQ)));
    }
    *lo = least(vlo);
    return i;
}

AVX2 static Py_ssize_t min_max_wide(float *x, Py_ssize_t n, const MinMax *p) {
    const __m256 lo = _mm256_set1_ps(p->lo), span = _mm256_set1_ps(p->span), m = _mm256_set1_ps(p->m),
                 s = _mm256_set1_ps(p->s);
    Py_ssize_t i = 0;
    for (; i + 8 <= n; i += 8) {
        __m256 v = _mm256_loadu_ps(x + i);
        if (p->floor)
            v = RAISE(v, lo);
        v = p->zero ? _mm256_setzero_ps() : _mm256_div_ps(_mm256_sub_ps(v, lo), span);
        if (p->normalize)
            v = _mm256_div_ps(_mm256_sub_ps(v, m), s);
        _mm256_storeu_ps(x + i, v);
    }
    return i;
}
#endif

/* ------------------------------------------------------------------------------------------------ Python */

static void release(Py_buffer *b, int n) {
    for (int i = 0; i < n; i++)
        PyBuffer_Release(&b[i]);
}

/* The element count of n float32 buffers of one length; else 0 with a ValueError set and the buffers released. */
static int float_buffers(Py_buffer *b, int n, Py_ssize_t *len) {
    for (int i = 0; i < n; i++) {
        if (b[i].len % 4 || b[i].len != b[0].len) {
            PyErr_Format(PyExc_ValueError, "buffers of %zd and %zd bytes: expected float32 buffers of one length",
                         b[0].len, b[i].len);
            release(b, n);
            return 0;
        }
    }
    *len = b[0].len / 4;
    return 1;
}

/* defm_logs and paper_logs: one signature, one of the two element steps */
static PyObject *logs(PyObject *args, int defm) {
    Py_buffer b[3];
    Logs p;
    if (!PyArg_ParseTuple(args, "y*w*w*ffffffp", &b[0], &b[1], &b[2], &p.k0, &p.k1, &p.m0, &p.s0, &p.m1, &p.s1,
                          &p.normalize))
        return NULL;
    Py_ssize_t n;
    if (!float_buffers(b, 3, &n))
        return NULL;
    const float *L = (const float *)b[0].buf;
    float *x = (float *)b[1].buf, *y = (float *)b[2].buf;
    float lo = INFINITY, hi = -INFINITY, lo_rest = INFINITY, hi_rest = -INFINITY;
    Py_ssize_t done = 0;
    Py_BEGIN_ALLOW_THREADS
#ifdef WIDE
    if (have_avx2)
        done = defm ? defm_wide(L, x, y, n, &p, &lo, &hi) : paper_wide(L, x, y, n, &p, &lo, &hi);
#endif
    if (defm)
        defm_one(L, x, y, done, n, &p, &lo_rest, &hi_rest);
    else
        paper_one(L, x, y, done, n, &p, &lo_rest, &hi_rest);
    Py_END_ALLOW_THREADS
    release(b, 3);
    lo = lo_rest < lo ? lo_rest : lo;
    hi = hi_rest > hi ? hi_rest : hi;
    return Py_BuildValue("dd", (double)lo, (double)hi);
}

static PyObject *defm_logs(PyObject *self, PyObject *args) { return logs(args, 1); }

static PyObject *paper_logs(PyObject *self, PyObject *args) { return logs(args, 0); }

static PyObject *positive_min(PyObject *self, PyObject *args) {
    Py_buffer b[1];
    if (!PyArg_ParseTuple(args, "y*", &b[0]))
        return NULL;
    Py_ssize_t n;
    if (!float_buffers(b, 1, &n))
        return NULL;
    const float *x = (const float *)b[0].buf;
    float lo = INFINITY;
    Py_ssize_t i = 0;
    Py_BEGIN_ALLOW_THREADS
#ifdef WIDE
    if (have_avx2)
        i = positive_min_wide(x, n, &lo);
#endif
    for (; i < n; i++)
        lo = (x[i] > 0.0f && x[i] < lo) ? x[i] : lo;
    Py_END_ALLOW_THREADS
    release(b, 1);
    return PyFloat_FromDouble((double)lo);
}

static PyObject *min_max_channel(PyObject *self, PyObject *args) {
    Py_buffer b[1];
    MinMax p;
    if (!PyArg_ParseTuple(args, "w*ffppffp", &b[0], &p.lo, &p.span, &p.floor, &p.zero, &p.m, &p.s, &p.normalize))
        return NULL;
    Py_ssize_t n;
    if (!float_buffers(b, 1, &n))
        return NULL;
    float *x = (float *)b[0].buf;
    Py_ssize_t done = 0;
    Py_BEGIN_ALLOW_THREADS
#ifdef WIDE
    if (have_avx2)
        done = min_max_wide(x, n, &p);
#endif
    min_max_one(x, done, n, &p);
    Py_END_ALLOW_THREADS
    release(b, 1);
    Py_RETURN_NONE;
}

/* use_wide(on) -> whether the wide loops now run: on only where the CPU has AVX2 (for the tests of both loops) */
static PyObject *use_wide(PyObject *self, PyObject *args) {
    int on;
    if (!PyArg_ParseTuple(args, "p", &on))
        return NULL;
#ifdef WIDE
    have_avx2 = on && __builtin_cpu_supports("avx2");
#endif
    return PyBool_FromLong(WIDE_LOOPS);
}

static PyMethodDef methods[] = {
    {"defm_logs", defm_logs, METH_VARARGS,
     "defm_logs(L, c0, c1, k0, k1, m0, s0, m1, s1, normalize) -> (min, max): c0 = L / k0, c1 = clamp(L / k1, 0, 1), "
     "each normalised when asked."},
    {"paper_logs", paper_logs, METH_VARARGS,
     "paper_logs(L, c1, c2, k1, k2, m1, s1, m2, s2, normalize) -> (least positive, max): c1 = L / k1, c2 = L / k2, "
     "each normalised when asked."},
    {"positive_min", positive_min, METH_VARARGS, "positive_min(x) -> the least element > 0, or inf."},
    {"min_max_channel", min_max_channel, METH_VARARGS,
     "min_max_channel(x, lo, span, floor, zero, m, s, normalize): x = (x - lo) / span in place (see the source)."},
    {"use_wide", use_wide, METH_VARARGS, "use_wide(on) -> whether the 8-wide loops now run (AVX2 CPUs only)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_log1p3", NULL, -1, methods};

PyMODINIT_FUNC PyInit__log1p3(void) {
#ifdef WIDE
    __builtin_cpu_init();
    have_avx2 = __builtin_cpu_supports("avx2");
#endif
    return PyModule_Create(&module);
}
