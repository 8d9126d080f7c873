/* The tick's four hot loops, compiled, each bit-identical to the NumPy form it replaces:
 *
 * render: plop_runtime.bev.render_stack's binning, cell by cell.
 *
 * The NumPy form spends its time in ~80 array calls over a few thousand cells; this does the same
 * float64 arithmetic in the same order (each product and sum as NumPy evaluates it, no fused
 * multiply-add: built with -ffp-contract=off), so the stack is bit-identical to the NumPy form
 * (tests/runtime/test_bev.py compares the two on random drives). log1p stays in NumPy (the caller
 * applies it to the returned lidar counts), so no libm difference can reach the output.
 *
 * render(out, cells, starts, slots, cos, sin, tx, ty, nx, ny, x0, y0, cell, occ, lid) -> bins
 *   out    float32 (5 * F * nx * ny), zeroed by the caller; planes 0-3 are written here
 *   cells  float64 (M, 6): x, y, n, lidar, cls, state of every kept frame's cells, frame after frame
 *   starts int64 (P + 1): frame p's cells are rows starts[p] .. starts[p + 1]
 *   slots  int64 (P): frame p's index k in the stack (0 .. F - 1)
 *   cos, sin, tx, ty  float64 (P): frame p's rigid motion into the current ego frame
 *   occ    int64 (M) out: flat (F * nx * ny) index of each occupied bin
 *   lid    float64 (M) out: summed lidar count of each occupied bin
 * Returns the number of occupied bins written to occ / lid.
 *
 * cells: plop_runtime.bev.frame_cells's reduction of one sweep and its box points to capture cells.
 *
 * cells(points, ncols, corners, cls, state, ground_z, x0, y0, cell, nx, ny, out, codes, counts) -> M
 *   points  float64 (P, ncols) x, y, z(, ...) of the sweep, C-contiguous
 *   corners float64 (K, 2) box points; cls, state int64 (K): their codes (1 + class / state index)
 *   out     float64 (nx * ny, 6) written: per occupied cell (increasing flat index) mean x, mean y,
 *           point count, lidar count, cls, state; codes int8 (nx * ny, 2) written: cls, state
 *   counts  int64 (3) written: non-finite points, ground points, points outside the capture grid
 * Returns the number of occupied cells M (rows 0 .. M - 1 of out and codes).
 *
 * argmax: plop_runtime.outputs.seg_classes's per-pixel argmax over the class planes, as np.argmax
 * (the first maximum wins; a NaN counts as the maximum, the first NaN wins).
 *
 * argmax(out, logits, classes)
 *   out     uint8 (H * W) written
 *   logits  float32 (classes, H, W), C-contiguous
 *
 * normalise: plop_runtime.image.normalise_image's table lookup, in one pass over the HWC image.
 *
 * normalise(out, image, tables)
 *   out    float32 (3, H, W), written
 *   image  uint8 (H, W, 3) RGB, C-contiguous
 *   tables float32 (3, 256): channel c's value v becomes tables[c][v] (computed by the caller)
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double w, sx, sy, lid;
    int64_t state, cls;
    Py_ssize_t local;
} Bin;

static int need(const char *func, Py_buffer *b, Py_ssize_t items, Py_ssize_t itemsize, const char *name) {
    if (b->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "_kernels.%s: %s has %zd bytes, expected %zd", func, name, b->len,
                     items * itemsize);
        return 0;
    }
    return 1;
}

static PyObject *render(PyObject *self, PyObject *args) {
    Py_buffer out, cells, starts, slots, cs, sn, tx, ty, occ, lid;
    Py_ssize_t nx, ny;
    double x0, y0, cell;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*y*y*y*nnddd" "w*w*", &out, &cells, &starts, &slots, &cs, &sn, &tx, &ty,
                          &nx, &ny, &x0, &y0, &cell, &occ, &lid))
        return NULL;
    PyObject *result = NULL;
    Py_buffer *all[] = {&out, &cells, &starts, &slots, &cs, &sn, &tx, &ty, &occ, &lid};
    int *map = NULL;
    Bin *bins = NULL;
    const Py_ssize_t p_count = slots.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t m = cells.len / (Py_ssize_t)(6 * sizeof(double));
    const Py_ssize_t size = nx * ny;
    if (size <= 0 || out.len % (Py_ssize_t)(5 * size * sizeof(float)) != 0) {
        PyErr_SetString(PyExc_ValueError, "_kernels.render: out is not 5 planes of whole nx * ny frames");
        goto done;
    }
    const Py_ssize_t frames = out.len / (Py_ssize_t)(5 * size * sizeof(float));
    const char *fn = "render";
    if (!need(fn, &cells, m, 6 * sizeof(double), "cells") || !need(fn, &starts, p_count + 1, sizeof(int64_t), "starts") ||
        !need(fn, &cs, p_count, sizeof(double), "cos") || !need(fn, &sn, p_count, sizeof(double), "sin") ||
        !need(fn, &tx, p_count, sizeof(double), "tx") || !need(fn, &ty, p_count, sizeof(double), "ty") ||
        !need(fn, &occ, m, sizeof(int64_t), "occ") || !need(fn, &lid, m, sizeof(double), "lid"))
        goto done;
    const int64_t *st = starts.buf, *sl = slots.buf;
    for (Py_ssize_t p = 0; p < p_count; p++) {
        if (st[p] < 0 || st[p] > st[p + 1] || st[p + 1] > m || sl[p] < 0 || sl[p] >= frames) {
            PyErr_SetString(PyExc_ValueError, "_kernels.render: frame starts or slots out of range");
            goto done;
        }
    }
    map = PyMem_Malloc((size_t)size * sizeof(int));
    bins = PyMem_Malloc((size_t)(m > 0 ? m : 1) * sizeof(Bin));
    if (!map || !bins) {
        PyErr_NoMemory();
        goto done;
    }
    float *planes = out.buf;
    const double *c = cells.buf, *cosv = cs.buf, *sinv = sn.buf, *txv = tx.buf, *tyv = ty.buf;
    int64_t *occ_out = occ.buf;
    double *lid_out = lid.buf;
    const Py_ssize_t plane = frames * size;
    Py_ssize_t written = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t p = 0; p < p_count; p++) {
        /* Each frame bins into its own block of the stack: bins never mix frames, so a per-frame map
         * over the nx * ny grid (10 kB, in L1) replaces the global sort of the NumPy form. */
        memset(map, 0xff, (size_t)size * sizeof(int));
        Py_ssize_t nb = 0;
        const double cf = cosv[p], sf = sinv[p], nsf = -sinv[p], tfx = txv[p], tfy = tyv[p];
        for (Py_ssize_t i = st[p]; i < st[p + 1]; i++) {
            const double *r = c + 6 * i;
            const double a = cf * r[0], b = nsf * r[1];
            const double x = (a + b) + tfx;
            const double e = sf * r[0], f = cf * r[1];
            const double y = (e + f) + tfy;
            const double ix = floor((x - x0) / cell), iy = floor((y - y0) / cell);
            if (!(ix >= 0 && ix < (double)nx && iy >= 0 && iy < (double)ny))
                continue;
            const Py_ssize_t local = (Py_ssize_t)(ix * (double)ny + iy);
            int k = map[local];
            if (k < 0) {
                k = (int)nb++;
                map[local] = k;
                bins[k] = (Bin){0.0, 0.0, 0.0, 0.0, 0, 0, local};
            }
            Bin *bn = bins + k;
            const double n = r[2];
            bn->w += n;
            bn->sx += n * x;
            bn->sy += n * y;
            bn->lid += r[3];
            const int64_t cl = (int64_t)r[4], sc = (int64_t)r[5];
            if (sc > bn->state) bn->state = sc;
            if (cl > bn->cls) bn->cls = cl;
        }
        const Py_ssize_t block = sl[p] * size;
        for (Py_ssize_t k = 0; k < nb; k++) {
            const Bin *bn = bins + k;
            if (bn->w == 0.0)
                continue;
            const Py_ssize_t ixi = bn->local / ny, iyi = bn->local % ny, flat = block + bn->local;
            planes[flat] = (float)((bn->sx / bn->w - (x0 + ((double)ixi + 0.5) * cell)) / cell);
            planes[plane + flat] = (float)((bn->sy / bn->w - (y0 + ((double)iyi + 0.5) * cell)) / cell);
            planes[2 * plane + flat] = (float)bn->state;
            planes[3 * plane + flat] = (float)bn->cls;
            occ_out[written] = flat;
            lid_out[written] = bn->lid;
            written++;
        }
    }
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(written);
done:
    PyMem_Free(map);
    PyMem_Free(bins);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

static PyObject *cells(PyObject *self, PyObject *args) {
    Py_buffer points, corners, cls, state, out, codes, counts;
    Py_ssize_t ncols, nx, ny;
    double ground_z, x0, y0, cell;
    if (!PyArg_ParseTuple(args, "y*ny*y*y*ddddnnw*w*w*", &points, &ncols, &corners, &cls, &state, &ground_z, &x0, &y0,
                          &cell, &nx, &ny, &out, &codes, &counts))
        return NULL;
    PyObject *result = NULL;
    Py_buffer *all[] = {&points, &corners, &cls, &state, &out, &codes, &counts};
    double *acc = NULL;
    int64_t *cnt = NULL;
    const Py_ssize_t size = nx * ny;
    const Py_ssize_t k_count = corners.len / (Py_ssize_t)(2 * sizeof(double));
    if (ncols < 3 || size <= 0 || points.len % (Py_ssize_t)(ncols * sizeof(double)) != 0) {
        PyErr_SetString(PyExc_ValueError, "_kernels.cells: points must be float64 (P, ncols >= 3), grid non-empty");
        goto done;
    }
    const Py_ssize_t p_count = points.len / (Py_ssize_t)(ncols * sizeof(double));
    const char *fn = "cells";
    if (!need(fn, &corners, k_count, 2 * sizeof(double), "corners") || !need(fn, &cls, k_count, sizeof(int64_t), "cls") ||
        !need(fn, &state, k_count, sizeof(int64_t), "state") || !need(fn, &out, size, 6 * sizeof(double), "out") ||
        !need(fn, &codes, size, 2, "codes") || !need(fn, &counts, 3, sizeof(int64_t), "counts"))
        goto done;
    /* Dense accumulators over the capture grid (a few thousand cells): sums of x, y, the lidar
     * count, then the point count and the two codes. */
    acc = PyMem_Calloc((size_t)size * 3, sizeof(double));
    cnt = PyMem_Calloc((size_t)size * 3, sizeof(int64_t));
    if (!acc || !cnt) {
        PyErr_NoMemory();
        goto done;
    }
    const double *pt = points.buf, *cr = corners.buf;
    const int64_t *cl = cls.buf, *sc = state.buf;
    double *o = out.buf;
    int8_t *cd = codes.buf;
    int64_t *stats = counts.buf;
    Py_ssize_t m = 0;
    Py_BEGIN_ALLOW_THREADS
    int64_t non_finite = 0, ground = 0, outside = 0;
    /* Lidar points first, then box points, each in input order: the order NumPy's bincount sums
     * the concatenation in, so every sum rounds the same. */
    for (Py_ssize_t i = 0; i < p_count; i++) {
        const double x = pt[ncols * i], y = pt[ncols * i + 1], z = pt[ncols * i + 2];
        if (!(isfinite(x) && isfinite(y) && isfinite(z))) {
            non_finite++;
            continue;
        }
        if (!(z >= ground_z)) {
            ground++;
            continue;
        }
        const double ix = floor((x - x0) / cell), iy = floor((y - y0) / cell);
        if (!(ix >= 0 && ix < (double)nx && iy >= 0 && iy < (double)ny)) {
            outside++;
            continue;
        }
        const Py_ssize_t f = (Py_ssize_t)(ix * (double)ny + iy);
        acc[3 * f] += x;
        acc[3 * f + 1] += y;
        cnt[3 * f]++;
        acc[3 * f + 2] += 1.0;
    }
    for (Py_ssize_t i = 0; i < k_count; i++) {
        const double x = cr[2 * i], y = cr[2 * i + 1];
        const double ix = floor((x - x0) / cell), iy = floor((y - y0) / cell);
        if (!(ix >= 0 && ix < (double)nx && iy >= 0 && iy < (double)ny))
            continue;
        const Py_ssize_t f = (Py_ssize_t)(ix * (double)ny + iy);
        acc[3 * f] += x;
        acc[3 * f + 1] += y;
        cnt[3 * f]++;
        if (cl[i] > cnt[3 * f + 1]) cnt[3 * f + 1] = cl[i];
        if (sc[i] > cnt[3 * f + 2]) cnt[3 * f + 2] = sc[i];
    }
    for (Py_ssize_t f = 0; f < size; f++) {
        if (cnt[3 * f] == 0)
            continue;
        const double w = (double)cnt[3 * f];
        double *row = o + 6 * m;
        row[0] = acc[3 * f] / w;
        row[1] = acc[3 * f + 1] / w;
        row[2] = w;
        row[3] = acc[3 * f + 2];
        row[4] = (double)(int8_t)cnt[3 * f + 1];
        row[5] = (double)(int8_t)cnt[3 * f + 2];
        cd[2 * m] = (int8_t)cnt[3 * f + 1];
        cd[2 * m + 1] = (int8_t)cnt[3 * f + 2];
        m++;
    }
    stats[0] = non_finite;
    stats[1] = ground;
    stats[2] = outside;
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(m);
done:
    PyMem_Free(acc);
    PyMem_Free(cnt);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

/* The argmax loops are built twice, for AVX2 and for baseline x86-64, and the loader picks one
 * (GCC / clang target_clones): the baseline build's compare-and-select over float and uint8 lanes
 * runs 1.8 ms at 7 x 224 x 400, the AVX2 one 0.4. Compare and select are exact in either. */
#if defined(__x86_64__) && (defined(__clang__) ? __clang_major__ >= 14 : defined(__GNUC__))
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

CLONES static int has_nan(const float *x, Py_ssize_t n) {
    int any = 0;
    for (Py_ssize_t i = 0; i < n; i++)
        any |= x[i] != x[i];
    return any;
}

/* Running maximum per pixel, plane by plane (each a contiguous read), branch-free. */
CLONES static void argmax_finite(const float *x, Py_ssize_t classes, Py_ssize_t pixels, float *best, unsigned char *o) {
    for (Py_ssize_t i = 0; i < pixels; i++) {
        best[i] = x[i];
        o[i] = 0;
    }
    for (Py_ssize_t c = 1; c < classes; c++) {
        const float *plane = x + c * pixels;
        const unsigned char cc = (unsigned char)c;
        for (Py_ssize_t i = 0; i < pixels; i++) {
            const int gt = plane[i] > best[i];
            best[i] = gt ? plane[i] : best[i];
            o[i] = gt ? cc : o[i];
        }
    }
}

/* With NaNs: a pixel is settled at its first NaN, as np.argmax does. */
static void argmax_nan(const float *x, Py_ssize_t classes, Py_ssize_t pixels, float *best, unsigned char *settled,
                       unsigned char *o) {
    for (Py_ssize_t i = 0; i < pixels; i++) {
        best[i] = x[i];
        o[i] = 0;
        settled[i] = isnan(x[i]) != 0;
    }
    for (Py_ssize_t c = 1; c < classes; c++) {
        const float *plane = x + c * pixels;
        for (Py_ssize_t i = 0; i < pixels; i++) {
            const float v = plane[i];
            if (settled[i])
                continue;
            if (isnan(v)) {
                o[i] = (unsigned char)c;
                settled[i] = 1;
            } else if (v > best[i]) {
                best[i] = v;
                o[i] = (unsigned char)c;
            }
        }
    }
}

static PyObject *argmax(PyObject *self, PyObject *args) {
    Py_buffer out, logits;
    Py_ssize_t classes;
    if (!PyArg_ParseTuple(args, "w*y*n", &out, &logits, &classes))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t pixels = out.len;
    if (classes < 1 || classes > 256 || logits.len != classes * pixels * (Py_ssize_t)sizeof(float)) {
        PyErr_SetString(PyExc_ValueError, "_kernels.argmax: expected out uint8 (H * W), logits float32 (C <= 256, H, W)");
        goto done;
    }
    const float *x = logits.buf;
    unsigned char *o = out.buf;
    int ok = 0;
    Py_BEGIN_ALLOW_THREADS
    float *best = malloc((size_t)(pixels > 0 ? pixels : 1) * sizeof(float));
    unsigned char *settled = malloc((size_t)(pixels > 0 ? pixels : 1));
    ok = best && settled;
    if (ok) {
        if (has_nan(x, classes * pixels))
            argmax_nan(x, classes, pixels, best, settled, o);
        else
            argmax_finite(x, classes, pixels, best, o);
    }
    free(best);
    free(settled);
    Py_END_ALLOW_THREADS
    if (!ok) {
        PyErr_NoMemory();
        goto done;
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&logits);
    return result;
}

static PyObject *normalise(PyObject *self, PyObject *args) {
    Py_buffer out, image, tables;
    if (!PyArg_ParseTuple(args, "w*y*y*", &out, &image, &tables))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t pixels = image.len / 3;
    if (image.len % 3 != 0 || out.len != pixels * (Py_ssize_t)(3 * sizeof(float)) ||
        tables.len != (Py_ssize_t)(3 * 256 * sizeof(float))) {
        PyErr_SetString(PyExc_ValueError, "_kernels.normalise: expected out float32 (3, H, W), image uint8 (H, W, 3), "
                                          "tables float32 (3, 256)");
        goto done;
    }
    const unsigned char *px = image.buf;
    const float *t = tables.buf;
    float *r = out.buf, *g = r + pixels, *b = g + pixels;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < pixels; i++) {
        r[i] = t[px[3 * i]];
        g[i] = t[256 + px[3 * i + 1]];
        b[i] = t[512 + px[3 * i + 2]];
    }
    Py_END_ALLOW_THREADS
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&out);
    PyBuffer_Release(&image);
    PyBuffer_Release(&tables);
    return result;
}

static PyMethodDef methods[] = {
    {"render", render, METH_VARARGS, "Bin every kept frame's cells into the BEV stack (see the module source)."},
    {"cells", cells, METH_VARARGS, "Reduce one sweep and its box points to capture cells (see the module source)."},
    {"argmax", argmax, METH_VARARGS, "Per-pixel argmax over class planes into uint8, as np.argmax (see the module source)."},
    {"normalise", normalise, METH_VARARGS, "Normalise an RGB uint8 HWC image into float32 CHW by per-channel tables."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernels",
                                    "Compiled tick loops for plop_runtime (each bit-identical to its NumPy form).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
