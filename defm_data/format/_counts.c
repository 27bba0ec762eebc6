/* How often each 16-bit value occurs in a frame: the count behind every frame summary and every exact `stats`.
 *
 * count_u16(pixels, lo, hi, values, counts) -> (distinct, outside)
 *   pixels: a C-contiguous buffer of uint16 (codes, or float16 bit patterns);
 *   values, counts: writable C-contiguous buffers of hi - lo + 1 uint16 and int64: their first `distinct`
 *   elements become the values of lo..hi that occur, ascending, and how often each does;
 *   outside: how many pixels lie outside lo..hi (not counted).
 *
 * Real depth repeats a value over neighbouring pixels, so one histogram would wait on its own last increment
 * pixel after pixel; four histograms, one for each pixel of a group of four, are summed at the end. Optional:
 * without a C compiler the package installs without it and counts with OpenCV instead (format/sample.py). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Each thread's histograms, kept between calls (at most 1 MiB): a fresh allocation of this size would come from
 * the kernel, zeroed page by page, on every frame. Zeroed here, the used part only. */
static _Thread_local uint32_t *kept = NULL;
static _Thread_local size_t kept_len = 0;

static uint32_t *histograms(size_t len) {
    if (len > kept_len) {
        uint32_t *grown = realloc(kept, len * sizeof(uint32_t));
        if (grown == NULL)
            return NULL;
        kept = grown;
        kept_len = len;
    }
    memset(kept, 0, len * sizeof(uint32_t));
    return kept;
}

static PyObject *count_u16(PyObject *self, PyObject *args) {
    Py_buffer in, vals, cnts;
    int lo, hi;
    if (!PyArg_ParseTuple(args, "y*iiw*w*", &in, &lo, &hi, &vals, &cnts))
        return NULL;
    PyObject *result = NULL;
    const int64_t w = (int64_t)hi - lo + 1;
    const int64_t n = in.len / 2;
    if (lo < 0 || hi > 0xFFFF || w < 1) {
        PyErr_Format(PyExc_ValueError, "range %d..%d is not within 0..65535", lo, hi);
    } else if (in.len % 2 || vals.len != w * 2 || cnts.len != w * 8) {
        PyErr_Format(PyExc_ValueError, "%zd pixel bytes, %zd value bytes and %zd count bytes for %lld values",
                     in.len, vals.len, cnts.len, (long long)w);
    } else if (n > 0xFFFFFFFFLL) {
        PyErr_SetString(PyExc_ValueError, "more than 2**32 - 1 pixels in one call");
    } else {
        uint32_t *h = histograms((size_t)(4 * w));
        if (h == NULL) {
            PyErr_NoMemory();
        } else {
            const uint16_t *p = (const uint16_t *)in.buf;
            uint32_t *h0 = h, *h1 = h + w, *h2 = h + 2 * w, *h3 = h + 3 * w;
            const uint32_t span = (uint32_t)w;
            uint64_t outside = 0;
            int64_t i = 0, distinct = 0;
            Py_BEGIN_ALLOW_THREADS
            for (; i + 4 <= n; i += 4) {
                /* a value below lo wraps around to a large slot: one comparison per pixel tests both ends */
                const uint32_t a = (uint32_t)((int)p[i] - lo), b = (uint32_t)((int)p[i + 1] - lo),
                               c = (uint32_t)((int)p[i + 2] - lo), d = (uint32_t)((int)p[i + 3] - lo);
                if ((a >= span) | (b >= span) | (c >= span) | (d >= span)) { /* rare: the guessed range was wrong */
                    if (a < span) h0[a]++; else outside++;
                    if (b < span) h1[b]++; else outside++;
                    if (c < span) h2[c]++; else outside++;
                    if (d < span) h3[d]++; else outside++;
                } else {
                    h0[a]++;
                    h1[b]++;
                    h2[c]++;
                    h3[d]++;
                }
            }
            for (; i < n; i++) {
                const uint32_t a = (uint32_t)((int)p[i] - lo);
                if (a < span) h0[a]++; else outside++;
            }
            uint16_t *v = (uint16_t *)vals.buf;
            int64_t *c = (int64_t *)cnts.buf;
            for (int64_t k = 0; k < w; k++) {
                const uint32_t total = h0[k] + h1[k] + h2[k] + h3[k];
                if (total) {
                    v[distinct] = (uint16_t)(lo + k);
                    c[distinct++] = total;
                }
            }
            Py_END_ALLOW_THREADS
            result = Py_BuildValue("LK", (long long)distinct, (unsigned long long)outside);
        }
    }
    PyBuffer_Release(&in);
    PyBuffer_Release(&vals);
    PyBuffer_Release(&cnts);
    return result;
}

static PyMethodDef methods[] = {
    {"count_u16", count_u16, METH_VARARGS,
     "count_u16(pixels, lo, hi, values, counts) -> (distinct, outside): the uint16 values of lo..hi that occur "
     "and how often, into values (uint16) and counts (int64)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_counts", NULL, -1, methods};

PyMODINIT_FUNC PyInit__counts(void) { return PyModule_Create(&module); }
