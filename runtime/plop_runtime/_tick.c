/* The tick's hot loops, compiled, each bit-identical to the NumPy form it replaces:
 *
 * render: plop_runtime.bev.render_stack's binning, cell by cell.
 *
 * The NumPy form spends its time in ~80 array calls over a few thousand cells; this does the same
 * float64 arithmetic in the same order (each product and sum as NumPy evaluates it, no fused
 * multiply-add: built with -ffp-contract=off), so the stack is bit-identical to the NumPy form
 * (tests/runtime/test_bev.py compares the two on random drives). log1p is NumPy's: lidar counts are
 * whole numbers, looked up in a table of np.log1p's float32 results (the caller builds it); a count
 * past the table is returned for the caller's np.log1p. No libm result can reach the output.
 *
 * render(out, cells, starts, slots, cos, sin, tx, ty, nx, ny, x0, y0, cell, log1p, occ, lid) -> rest
 *   out    float32 (5 * F * nx * ny), written whole: each frame's block of the five planes is zeroed
 *          just before that frame is binned into it (so the scattered writes land in lines the
 *          zeroing has just brought in, instead of a zero pass over the whole megabyte first)
 *   cells  float64 (M, 6): x, y, n, lidar, cls, state of every kept frame's cells, frame after frame
 *   starts int64 (P + 1): frame p's cells are rows starts[p] .. starts[p + 1]
 *   slots  int64 (P): frame p's index k in the stack (0 .. F - 1), strictly increasing
 *   cos, sin, tx, ty  float64 (P): frame p's rigid motion into the current ego frame
 *   log1p  float32 (L): log1p(v) as NumPy rounds it to float32, for the whole lidar counts v < L
 *   occ    int64 (M) out: flat (F * nx * ny) index of each occupied bin whose lidar count is not in
 *          the table (plane 4 left for the caller's np.log1p)
 *   lid    float64 (M) out: the summed lidar count of those bins
 * Returns the number of bins written to occ / lid (usually 0).
 *
 * cells: plop_runtime.bev.frame_cells's reduction of one sweep and its box points to capture cells.
 *
 * cells(points, ncols, boxes, cos, sin, cls, state, ground_z, x0, y0, cell, nx, ny, out, codes, counts) -> M
 *   points  float32 or float64 (P, ncols) x, y, z(, ...) of the sweep, C-contiguous (float32 is
 *           widened point by point, exactly as NumPy's astype does)
 *   boxes   float64 (K, 5) the valid boxes [x, y, yaw, length, width]; cos, sin float64 (K) of their
 *           yaw (NumPy's); cls, state int64 (K) their class and state indices. Each box adds five
 *           points, its four corners and its centre, computed as geometry.box_points does
 *   out     float64 (nx * ny, 6) written: per occupied cell (increasing flat index) mean x, mean y,
 *           point count, lidar count, cls, state (1 + the highest index, 0 without a box point);
 *           codes int8 (nx * ny, 2) written: cls, state
 *   counts  int64 (3) written: non-finite points, ground points, points outside the capture grid
 * Returns the number of occupied cells M (rows 0 .. M - 1 of out and codes).
 *
 * lookup: plop_runtime.tracks.TrackFrame.lookup over a track window, every frame at once.
 *
 * lookup(ids, frames, xy, known)
 *   ids     int64 (n): the track ids wanted
 *   frames  tuple of (slot, frame ids int64 (M) ascending and unique, world float64 (M, 2)), each
 *           slot in 0 .. L - 1
 *   xy      float64 (n, L, 2), known bool (n, L): where id i is in the frame of slot j, row i step j
 *           gets its world centre and known True; the rest is left as it is
 *
 * tracks: plop_runtime.tracks.fill_gaps then geometry.world_to_ego of a window, the same float64
 * operations in the same order.
 *
 * tracks(xy, known, L, linear, first_slot, cos, sin, px, py, out) -> gaps
 *   xy      float64 (n, L, 2) world positions, known bool (n, L): read only
 *   linear  1: "linear" gap fill, 0: "hold"
 *   first_slot  steps before it are warm-up, not counted as gaps
 *   cos, sin, px, py  the current ego pose (cos and sin of its yaw computed by NumPy, as
 *           world_to_ego does)
 *   out     float64 (n, L, 2) written: the filled window in the current ego frame
 * Returns the number of unknown steps at or after first_slot.
 *
 * check: the all-good fast path of plop_runtime.outputs.check_outputs, one pass.
 *
 * check(coef, sigma, pi, K, tol) -> bool
 *   coef, sigma, pi  float32, C-contiguous, A * K modes; pi (A, K)
 *   True when every coef is finite, every sigma in (0, inf), every pi >= 0 and each agent's pi sum
 *   (float64, NumPy's pairwise summation order, so the same rounding as np.add.reduce) within tol
 *   of 1. False sends the caller to the NumPy checks, which say what failed.
 *
 * decode: plop_runtime.outputs.OutputDecoder.decode, ranking and evaluating every agent at once.
 *
 * decode(coef, sigma, pi, origins, basis_t, coef_out, pi_out, means, sigmas)
 *   coef float32 (A, K, 2, D), sigma float32 (A, K, 2, T), pi float32 (A, K), origins float64
 *   (A, 2), basis_t float64 (D, T); written: coef_out float64 (A, K, 2, D), pi_out (A, K), means
 *   (A, K, T, 2), sigmas (A, K, T, 2), modes ranked as np.argsort(-pi, kind="stable") (NaN last).
 *   A mean is ((c_0 b_0t + c_1 b_1t) + c_2 b_2t) + ... + origin, products and sums in that order,
 *   as the NumPy form computes it.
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

/* A C-contiguous buffer of items of one of the struct kinds in `kinds` (e.g. "lq" for int64), of
 * `itemsize` bytes (0: any size, e.g. "fd" for float32 or float64), native byte order: used where a
 * kernel takes more than one type (the sweep) or items out of a tuple (the track frames). The other
 * buffers are checked for size only; their Python callers build them with the dtypes documented above. */
static int typed(PyObject *obj, Py_buffer *b, const char *kinds, Py_ssize_t itemsize, const char *func, const char *name) {
    if (PyObject_GetBuffer(obj, b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0)
        return 0;
    const char *f = b->format ? b->format : "B";
    const int little = PY_LITTLE_ENDIAN;
    if (*f == '=' || *f == '@' || (*f == '<' && little) || (*f == '>' && !little))
        f++;
    if ((itemsize && b->itemsize != itemsize) || strlen(f) != 1 || !strchr(kinds, *f)) {
        PyErr_Format(PyExc_ValueError, "_tick.%s: %s must be C-contiguous %zd-byte '%s' items, got format '%s'",
                     func, name, itemsize, kinds, b->format ? b->format : "B");
        PyBuffer_Release(b);
        return 0;
    }
    return 1;
}

/* v / cell, skipping the division for 1 m cells (the presets'): x / 1.0 is x exactly, NaN and
 * infinities included, so the result is the same bits either way. */
static inline double per_cell(double v, double cell, int unit) { return unit ? v : v / cell; }

static int need(const char *func, Py_buffer *b, Py_ssize_t items, Py_ssize_t itemsize, const char *name) {
    if (b->len != items * itemsize) {
        PyErr_Format(PyExc_ValueError, "_tick.%s: %s has %zd bytes, expected %zd", func, name, b->len,
                     items * itemsize);
        return 0;
    }
    return 1;
}

static PyObject *render(PyObject *self, PyObject *args) {
    Py_buffer out, cells, starts, slots, cs, sn, tx, ty, table, occ, lid;
    Py_ssize_t nx, ny;
    double x0, y0, cell;
    if (!PyArg_ParseTuple(args, "w*y*y*y*y*y*y*y*nnddd" "y*w*w*", &out, &cells, &starts, &slots, &cs, &sn, &tx, &ty,
                          &nx, &ny, &x0, &y0, &cell, &table, &occ, &lid))
        return NULL;
    PyObject *result = NULL;
    Py_buffer *all[] = {&out, &cells, &starts, &slots, &cs, &sn, &tx, &ty, &table, &occ, &lid};
    int *map = NULL;
    Bin *bins = NULL;
    const Py_ssize_t p_count = slots.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t m = cells.len / (Py_ssize_t)(6 * sizeof(double));
    const Py_ssize_t size = nx * ny;
    const Py_ssize_t t_count = table.len / (Py_ssize_t)sizeof(float);
    if (size <= 0 || out.len % (Py_ssize_t)(5 * size * sizeof(float)) != 0) {
        PyErr_SetString(PyExc_ValueError, "_tick.render: out is not 5 planes of whole nx * ny frames");
        goto done;
    }
    const Py_ssize_t frames = out.len / (Py_ssize_t)(5 * size * sizeof(float));
    const char *fn = "render";
    if (!need(fn, &cells, m, 6 * sizeof(double), "cells") || !need(fn, &starts, p_count + 1, sizeof(int64_t), "starts") ||
        !need(fn, &cs, p_count, sizeof(double), "cos") || !need(fn, &sn, p_count, sizeof(double), "sin") ||
        !need(fn, &tx, p_count, sizeof(double), "tx") || !need(fn, &ty, p_count, sizeof(double), "ty") ||
        !need(fn, &table, t_count, sizeof(float), "log1p") || !need(fn, &occ, m, sizeof(int64_t), "occ") ||
        !need(fn, &lid, m, sizeof(double), "lid"))
        goto done;
    const int64_t *st = starts.buf, *sl = slots.buf;
    for (Py_ssize_t p = 0; p < p_count; p++) {
        if (st[p] < 0 || st[p] > st[p + 1] || st[p + 1] > m || sl[p] < 0 || sl[p] >= frames ||
            (p > 0 && sl[p] <= sl[p - 1])) {
            PyErr_SetString(PyExc_ValueError, "_tick.render: frame starts or slots out of range (slots must increase)");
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
    const float *log_table = table.buf;
    const double *c = cells.buf, *cosv = cs.buf, *sinv = sn.buf, *txv = tx.buf, *tyv = ty.buf;
    int64_t *occ_out = occ.buf;
    double *lid_out = lid.buf;
    const Py_ssize_t plane = frames * size;
    Py_ssize_t rest = 0, zeroed = 0;
    const int unit = cell == 1.0;
    Py_BEGIN_ALLOW_THREADS
    memset(map, 0xff, (size_t)size * sizeof(int));
    for (Py_ssize_t p = 0; p <= p_count; p++) {
        /* Zero the frame blocks up to this frame's (missing frames' blocks stay zero), then bin. */
        const Py_ssize_t upto = p < p_count ? sl[p] + 1 : frames;
        for (; zeroed < upto; zeroed++)
            for (int q = 0; q < 5; q++)
                memset(planes + q * plane + zeroed * size, 0, (size_t)size * sizeof(float));
        if (p == p_count)
            break;
        /* Each frame bins into its own block of the stack: bins never mix frames, so a map over the
         * nx * ny grid (10 kB, in L1; cleared once, then only at the entries a frame used) replaces
         * the global sort of the NumPy form. */
        Py_ssize_t nb = 0;
        const double cf = cosv[p], sf = sinv[p], nsf = -sinv[p], tfx = txv[p], tfy = tyv[p];
        for (Py_ssize_t i = st[p]; i < st[p + 1]; i++) {
            const double *r = c + 6 * i;
            const double a = cf * r[0], b = nsf * r[1];
            const double x = (a + b) + tfx;
            const double e = sf * r[0], f = cf * r[1];
            const double y = (e + f) + tfy;
            const double ix = floor(per_cell(x - x0, cell, unit)), iy = floor(per_cell(y - y0, cell, unit));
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
            map[bn->local] = -1;
            if (bn->w == 0.0)
                continue;
            const Py_ssize_t ixi = bn->local / ny, iyi = bn->local % ny, flat = block + bn->local;
            planes[flat] = (float)per_cell(bn->sx / bn->w - (x0 + ((double)ixi + 0.5) * cell), cell, unit);
            planes[plane + flat] = (float)per_cell(bn->sy / bn->w - (y0 + ((double)iyi + 0.5) * cell), cell, unit);
            planes[2 * plane + flat] = (float)bn->state;
            planes[3 * plane + flat] = (float)bn->cls;
            /* A whole lidar count below the table's length: NumPy's own log1p result, looked up. */
            if (bn->lid >= 0.0 && bn->lid < (double)t_count && bn->lid == floor(bn->lid)) {
                planes[4 * plane + flat] = log_table[(Py_ssize_t)bn->lid];
            } else {
                occ_out[rest] = flat;
                lid_out[rest] = bn->lid;
                rest++;
            }
        }
    }
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(rest);
done:
    PyMem_Free(map);
    PyMem_Free(bins);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

static PyObject *cells(PyObject *self, PyObject *args) {
    PyObject *points_obj;
    Py_buffer points, boxes, cs, sn, cls, state, out, codes, counts;
    Py_ssize_t ncols, nx, ny;
    double ground_z, x0, y0, cell;
    if (!PyArg_ParseTuple(args, "Ony*y*y*y*y*ddddnnw*w*w*", &points_obj, &ncols, &boxes, &cs, &sn, &cls, &state, &ground_z,
                          &x0, &y0, &cell, &nx, &ny, &out, &codes, &counts))
        return NULL;
    PyObject *result = NULL;
    const char *fn = "cells";
    int have_points = typed(points_obj, &points, "fd", 0, fn, "points");
    Py_buffer *all[] = {&boxes, &cs, &sn, &cls, &state, &out, &codes, &counts};
    int *map = NULL;
    double *acc = NULL;
    int64_t *cnt = NULL;
    if (!have_points)
        goto done;
    const Py_ssize_t size = nx * ny;
    const Py_ssize_t n_boxes = boxes.len / (Py_ssize_t)(5 * sizeof(double));
    const Py_ssize_t k_count = 5 * n_boxes;
    if (ncols < 3 || size <= 0 || points.len % (ncols * points.itemsize) != 0) {
        PyErr_SetString(PyExc_ValueError, "_tick.cells: points must be (P, ncols >= 3), grid non-empty");
        goto done;
    }
    const Py_ssize_t p_count = points.len / (ncols * points.itemsize);
    if (!need(fn, &boxes, n_boxes, 5 * sizeof(double), "boxes") || !need(fn, &cs, n_boxes, sizeof(double), "cos") ||
        !need(fn, &sn, n_boxes, sizeof(double), "sin") || !need(fn, &cls, n_boxes, sizeof(int64_t), "cls") ||
        !need(fn, &state, n_boxes, sizeof(int64_t), "state") || !need(fn, &out, size, 6 * sizeof(double), "out") ||
        !need(fn, &codes, size, 2, "codes") || !need(fn, &counts, 3, sizeof(int64_t), "counts"))
        goto done;
    /* A map over the capture grid (one int a cell: 30 kB at the paper preset, zeroed once) to
     * per-cell sums held only for the occupied cells: dense double accumulators over the whole
     * grid were 360 kB to clear every tick. Sums of x, y, the lidar count; the point count and the
     * two codes. */
    const Py_ssize_t most = p_count + k_count < size ? p_count + k_count : size;
    map = PyMem_Malloc((size_t)size * sizeof(int));
    acc = PyMem_Malloc((size_t)(most > 0 ? most : 1) * 3 * sizeof(double));
    cnt = PyMem_Malloc((size_t)(most > 0 ? most : 1) * 3 * sizeof(int64_t));
    if (!map || !acc || !cnt) {
        PyErr_NoMemory();
        goto done;
    }
    const float *pf = points.itemsize == 4 ? points.buf : NULL;
    const double *pd = points.itemsize == 8 ? points.buf : NULL;
    const double *bx = boxes.buf, *bc = cs.buf, *bs = sn.buf;
    const int64_t *cl = cls.buf, *sc = state.buf;
    /* geometry.box_points' unit offsets: the four corners, then the centre. */
    static const double half[5][2] = {{0.5, 0.5}, {0.5, -0.5}, {-0.5, -0.5}, {-0.5, 0.5}, {0.0, 0.0}};
    double *o = out.buf;
    int8_t *cd = codes.buf;
    int64_t *stats = counts.buf;
    Py_ssize_t m = 0, used = 0;
    const int unit = cell == 1.0;
    Py_BEGIN_ALLOW_THREADS
    memset(map, 0xff, (size_t)size * sizeof(int));
    int64_t non_finite = 0, ground = 0, outside = 0;
    /* Lidar points first, then box points, each in input order: the order NumPy's bincount sums
     * the concatenation in, so every sum rounds the same. */
    for (Py_ssize_t i = 0; i < p_count + k_count; i++) {
        const int lidar = i < p_count;
        double x, y;
        if (lidar) {
            const double z = pf ? (double)pf[ncols * i + 2] : pd[ncols * i + 2];
            x = pf ? (double)pf[ncols * i] : pd[ncols * i];
            y = pf ? (double)pf[ncols * i + 1] : pd[ncols * i + 1];
            if (!(isfinite(x) && isfinite(y) && isfinite(z))) {
                non_finite++;
                continue;
            }
            if (!(z >= ground_z)) {
                ground++;
                continue;
            }
        } else {  /* box_points: ((c l0 - s l1) + x, (s l0 + c l1) + y), l = half * (length, width) */
            const Py_ssize_t j = (i - p_count) / 5, q = (i - p_count) % 5;
            const double *b = bx + 5 * j;
            const double l0 = half[q][0] * b[3], l1 = half[q][1] * b[4];
            const double cx = bc[j] * l0, sy = bs[j] * l1, sx = bs[j] * l0, cy = bc[j] * l1;
            x = (cx - sy) + b[0];
            y = (sx + cy) + b[1];
        }
        const double ix = floor(per_cell(x - x0, cell, unit)), iy = floor(per_cell(y - y0, cell, unit));
        if (!(ix >= 0 && ix < (double)nx && iy >= 0 && iy < (double)ny)) {
            if (lidar)
                outside++;
            continue;
        }
        const Py_ssize_t f = (Py_ssize_t)(ix * (double)ny + iy);
        int b = map[f];
        if (b < 0) {
            b = (int)used++;
            map[f] = b;
            acc[3 * b] = acc[3 * b + 1] = acc[3 * b + 2] = 0.0;
            cnt[3 * b] = cnt[3 * b + 1] = cnt[3 * b + 2] = 0;
        }
        acc[3 * b] += x;
        acc[3 * b + 1] += y;
        cnt[3 * b]++;
        if (lidar) {
            acc[3 * b + 2] += 1.0;
        } else {
            const Py_ssize_t j = (i - p_count) / 5;
            if (cl[j] + 1 > cnt[3 * b + 1]) cnt[3 * b + 1] = cl[j] + 1;
            if (sc[j] + 1 > cnt[3 * b + 2]) cnt[3 * b + 2] = sc[j] + 1;
        }
    }
    for (Py_ssize_t f = 0; f < size; f++) {  /* increasing flat index, as np.flatnonzero gives them */
        const int b = map[f];
        if (b < 0)
            continue;
        const double w = (double)cnt[3 * b];
        double *row = o + 6 * m;
        row[0] = acc[3 * b] / w;
        row[1] = acc[3 * b + 1] / w;
        row[2] = w;
        row[3] = acc[3 * b + 2];
        row[4] = (double)(int8_t)cnt[3 * b + 1];
        row[5] = (double)(int8_t)cnt[3 * b + 2];
        cd[2 * m] = (int8_t)cnt[3 * b + 1];
        cd[2 * m + 1] = (int8_t)cnt[3 * b + 2];
        m++;
    }
    stats[0] = non_finite;
    stats[1] = ground;
    stats[2] = outside;
    Py_END_ALLOW_THREADS
    result = PyLong_FromSsize_t(m);
done:
    PyMem_Free(map);
    PyMem_Free(acc);
    PyMem_Free(cnt);
    if (have_points)
        PyBuffer_Release(&points);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

static PyObject *lookup(PyObject *self, PyObject *args) {
    Py_buffer ids, xy, known;
    PyObject *frames;
    if (!PyArg_ParseTuple(args, "y*O!w*w*", &ids, &PyTuple_Type, &frames, &xy, &known))
        return NULL;
    PyObject *result = NULL;
    const Py_ssize_t n = ids.len / (Py_ssize_t)sizeof(int64_t);
    const Py_ssize_t length = n > 0 ? known.len / n : 0;
    const char *fn = "lookup";
    if (!need(fn, &ids, n, sizeof(int64_t), "ids") || !need(fn, &known, n, length, "known") ||
        !need(fn, &xy, n * length, 2 * sizeof(double), "xy"))
        goto done;
    const int64_t *want = ids.buf;
    double *pos = xy.buf;
    unsigned char *seen = known.buf;
    for (Py_ssize_t f = 0; f < PyTuple_GET_SIZE(frames); f++) {
        PyObject *item = PyTuple_GET_ITEM(frames, f);
        if (!PyTuple_Check(item) || PyTuple_GET_SIZE(item) != 3) {
            PyErr_SetString(PyExc_ValueError, "_tick.lookup: frames must be (slot, ids, world) tuples");
            goto done;
        }
        const Py_ssize_t slot = PyNumber_AsSsize_t(PyTuple_GET_ITEM(item, 0), PyExc_OverflowError);
        if (slot == -1 && PyErr_Occurred())
            goto done;
        if (slot < 0 || slot >= length) {
            PyErr_Format(PyExc_ValueError, "_tick.lookup: slot %zd outside the window 0 .. %zd", slot, length - 1);
            goto done;
        }
        Py_buffer fid, world;
        if (!typed(PyTuple_GET_ITEM(item, 1), &fid, "lq", sizeof(int64_t), fn, "frame ids"))
            goto done;
        if (!typed(PyTuple_GET_ITEM(item, 2), &world, "d", sizeof(double), fn, "frame world")) {
            PyBuffer_Release(&fid);
            goto done;
        }
        const Py_ssize_t m = fid.len / (Py_ssize_t)sizeof(int64_t);
        if (world.len != m * (Py_ssize_t)(2 * sizeof(double))) {
            PyErr_SetString(PyExc_ValueError, "_tick.lookup: a frame's world must be (M, 2) for its M ids");
            PyBuffer_Release(&fid);
            PyBuffer_Release(&world);
            goto done;
        }
        const int64_t *have = fid.buf;
        const double *w = world.buf;
        for (Py_ssize_t i = 0; i < n; i++) {
            /* The frame's column is replaced whole (a second frame of the same tick wins), as in NumPy. */
            pos[2 * (i * length + slot)] = pos[2 * (i * length + slot) + 1] = 0.0;
            seen[i * length + slot] = 0;
            /* np.searchsorted's left insertion point; the ids are unique, so a hit is the one row. */
            Py_ssize_t lo = 0, hi = m;
            while (lo < hi) {
                const Py_ssize_t mid = lo + (hi - lo) / 2;
                if (have[mid] < want[i]) lo = mid + 1; else hi = mid;
            }
            if (lo < m && have[lo] == want[i]) {
                pos[2 * (i * length + slot)] = w[2 * lo];
                pos[2 * (i * length + slot) + 1] = w[2 * lo + 1];
                seen[i * length + slot] = 1;
            }
        }
        PyBuffer_Release(&fid);
        PyBuffer_Release(&world);
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&ids);
    PyBuffer_Release(&xy);
    PyBuffer_Release(&known);
    return result;
}

static PyObject *tracks(PyObject *self, PyObject *args) {
    Py_buffer xy, known, out;
    Py_ssize_t length, first_slot;
    int linear;
    double c, s, px, py;
    if (!PyArg_ParseTuple(args, "y*y*npndddd" "w*", &xy, &known, &length, &linear, &first_slot, &c, &s, &px, &py, &out))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t *prev = NULL, *next = NULL;
    const char *fn = "tracks";
    if (length <= 0 || known.len % length != 0) {
        PyErr_SetString(PyExc_ValueError, "_tick.tracks: known must be (n, L) with L > 0");
        goto done;
    }
    const Py_ssize_t n = known.len / length;
    if (!need(fn, &xy, n * length, 2 * sizeof(double), "xy") || !need(fn, &out, n * length, 2 * sizeof(double), "out"))
        goto done;
    prev = PyMem_Malloc((size_t)length * sizeof(Py_ssize_t));
    next = PyMem_Malloc((size_t)length * sizeof(Py_ssize_t));
    if (!prev || !next) {
        PyErr_NoMemory();
        goto done;
    }
    const double *v = xy.buf;
    const unsigned char *k = known.buf;
    double *o = out.buf;
    const double ns = -s;
    Py_ssize_t gaps = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        const double *vi = v + 2 * i * length;
        const unsigned char *ki = k + i * length;
        double *oi = o + 2 * i * length;
        Py_ssize_t last_known = -1, unknown = 0;
        for (Py_ssize_t j = 0; j < length; j++) {
            if (ki[j]) last_known = j;
            else {
                unknown++;
                if (j >= first_slot) gaps++;
            }
            prev[j] = last_known;
        }
        Py_ssize_t first_known = length;
        for (Py_ssize_t j = length - 1; j >= 0; j--) {
            if (ki[j]) first_known = j;
            next[j] = first_known;
        }
        /* fill_gaps: the filled value of each unknown step, from the original values only. */
        const Py_ssize_t first = next[0], last = prev[length - 1];
        const Py_ssize_t span = last > first ? last - first : 1;
        const double *fxy = vi + 2 * (first < length - 1 ? first : length - 1);
        const double *lxy = vi + 2 * (last > 0 ? last : 0);
        double vel[2];
        for (int a = 0; a < 2; a++)
            vel[a] = last > first ? (lxy[a] - fxy[a]) / (double)span : 0.0;
        for (Py_ssize_t j = 0; j < length; j++) {
            double filled[2] = {vi[2 * j], vi[2 * j + 1]};
            if (unknown && !ki[j]) {
                const int has_prev = prev[j] >= 0, has_next = next[j] < length;
                if (!has_prev) {  /* before the first known step: back at the observed velocity */
                    for (int a = 0; a < 2; a++)
                        filled[a] = fxy[a] - vel[a] * (double)(first - j);
                } else {
                    const Py_ssize_t bi = prev[j], ai = has_next ? next[j] : prev[j];
                    for (int a = 0; a < 2; a++) {
                        const double before = vi[2 * bi + a], after = vi[2 * ai + a];
                        if (linear) {
                            const int inner = has_next && next[j] > prev[j];
                            const double w = inner ? (double)(j - prev[j]) / (double)(next[j] - prev[j]) : 0.0;
                            filled[a] = before + w * (after - before);
                        } else {
                            filled[a] = before;
                        }
                    }
                }
            }
            /* world_to_ego: d = p - pose; (c dx + s dy, (-s) dx + c dy). */
            const double dx = filled[0] - px, dy = filled[1] - py;
            oi[2 * j] = c * dx + s * dy;
            oi[2 * j + 1] = ns * dx + c * dy;
        }
    }
    result = PyLong_FromSsize_t(gaps);
done:
    PyMem_Free(prev);
    PyMem_Free(next);
    PyBuffer_Release(&xy);
    PyBuffer_Release(&known);
    PyBuffer_Release(&out);
    return result;
}

/* NumPy's pairwise sum of n doubles (numpy/_core/src/umath/loops_utils.h.src, pairwise_sum): a
 * plain loop under 8 items, eight running sums up to 128, halves beyond. */
static double pairwise(const double *a, Py_ssize_t n) {
    if (n < 8) {
        double res = 0.0;
        for (Py_ssize_t i = 0; i < n; i++)
            res += a[i];
        return res;
    }
    if (n <= 128) {
        double r[8];
        for (int j = 0; j < 8; j++)
            r[j] = a[j];
        Py_ssize_t i;
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++)
                r[j] += a[i + j];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++)
            res += a[i];
        return res;
    }
    Py_ssize_t n2 = n / 2;
    n2 -= n2 % 8;
    return pairwise(a, n2) + pairwise(a + n2, n - n2);
}

static PyObject *check(PyObject *self, PyObject *args) {
    Py_buffer coef, sigma, pi;
    Py_ssize_t k;
    double tol;
    if (!PyArg_ParseTuple(args, "y*y*y*nd", &coef, &sigma, &pi, &k, &tol))
        return NULL;
    PyObject *result = NULL;
    double *row = NULL;
    if (k <= 0 || pi.len % (Py_ssize_t)(k * sizeof(float)) != 0 || coef.len % (Py_ssize_t)sizeof(float) != 0 ||
        sigma.len % (Py_ssize_t)sizeof(float) != 0) {
        PyErr_SetString(PyExc_ValueError, "_tick.check: pi must be float32 (A, K) with K > 0");
        goto done;
    }
    row = PyMem_Malloc((size_t)k * sizeof(double));
    if (!row) {
        PyErr_NoMemory();
        goto done;
    }
    const float *c = coef.buf, *sg = sigma.buf, *p = pi.buf;
    const Py_ssize_t nc = coef.len / (Py_ssize_t)sizeof(float), ns = sigma.len / (Py_ssize_t)sizeof(float);
    const Py_ssize_t agents = pi.len / (Py_ssize_t)(k * sizeof(float));
    int ok = 1;
    for (Py_ssize_t i = 0; i < nc && ok; i++)
        ok = isfinite(c[i]);
    for (Py_ssize_t i = 0; i < ns && ok; i++)
        ok = sg[i] > 0.0f && sg[i] < INFINITY;
    for (Py_ssize_t a = 0; a < agents && ok; a++) {
        for (Py_ssize_t j = 0; j < k; j++) {
            ok &= p[a * k + j] >= 0.0f;
            row[j] = (double)p[a * k + j];
        }
        const double sum = pairwise(row, k);
        ok &= 1.0 - tol <= sum && sum <= 1.0 + tol;
    }
    result = PyBool_FromLong(ok);
done:
    PyMem_Free(row);
    PyBuffer_Release(&coef);
    PyBuffer_Release(&sigma);
    PyBuffer_Release(&pi);
    return result;
}

static PyObject *decode(PyObject *self, PyObject *args) {
    Py_buffer coef, sigma, pi, origins, basis, coef_out, pi_out, means, sigmas;
    Py_ssize_t agents, k, d, t;
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*nnnn" "w*w*w*w*", &coef, &sigma, &pi, &origins, &basis, &agents, &k, &d, &t,
                          &coef_out, &pi_out, &means, &sigmas))
        return NULL;
    PyObject *result = NULL;
    Py_buffer *all[] = {&coef, &sigma, &pi, &origins, &basis, &coef_out, &pi_out, &means, &sigmas};
    Py_ssize_t *order = NULL;
    const char *fn = "decode";
    if (agents < 0 || k <= 0 || d <= 0 || t <= 0) {
        PyErr_SetString(PyExc_ValueError, "_tick.decode: sizes must be A >= 0 and K, D, T > 0");
        goto done;
    }
    if (!need(fn, &coef, agents * k * 2 * d, sizeof(float), "coef") ||
        !need(fn, &sigma, agents * k * 2 * t, sizeof(float), "sigma") || !need(fn, &pi, agents * k, sizeof(float), "pi") ||
        !need(fn, &origins, agents * 2, sizeof(double), "origins") || !need(fn, &basis, d * t, sizeof(double), "basis_t") ||
        !need(fn, &coef_out, agents * k * 2 * d, sizeof(double), "coef_out") ||
        !need(fn, &pi_out, agents * k, sizeof(double), "pi_out") ||
        !need(fn, &means, agents * k * t * 2, sizeof(double), "means") ||
        !need(fn, &sigmas, agents * k * t * 2, sizeof(double), "sigmas"))
        goto done;
    order = PyMem_Malloc((size_t)k * sizeof(Py_ssize_t));
    if (!order) {
        PyErr_NoMemory();
        goto done;
    }
    const float *c = coef.buf, *sg = sigma.buf, *p = pi.buf;
    const double *org = origins.buf, *b = basis.buf;
    double *co = coef_out.buf, *po = pi_out.buf, *mo = means.buf, *so = sigmas.buf;
    for (Py_ssize_t a = 0; a < agents; a++) {
        const float *pa = p + a * k;
        /* Stable insertion sort on the key -pi (NaN keys last, as NumPy sorts them). */
        for (Py_ssize_t j = 0; j < k; j++) {
            const float key = -pa[j];
            Py_ssize_t i = j;
            while (i > 0) {
                const float prev = -pa[order[i - 1]];
                const int before = key < prev || (!isnan(key) && isnan(prev));
                if (!before)
                    break;
                order[i] = order[i - 1];
                i--;
            }
            order[i] = j;
        }
        for (Py_ssize_t r = 0; r < k; r++) {
            const Py_ssize_t m = order[r];
            po[a * k + r] = (double)pa[m];
            const float *cm = c + (a * k + m) * 2 * d, *sm = sg + (a * k + m) * 2 * t;
            double *cr = co + (a * k + r) * 2 * d, *mr = mo + (a * k + r) * t * 2, *sr = so + (a * k + r) * t * 2;
            for (Py_ssize_t q = 0; q < 2 * d; q++)
                cr[q] = (double)cm[q];
            for (int axis = 0; axis < 2; axis++) {
                const double *ca = cr + axis * d, o = org[2 * a + axis];
                for (Py_ssize_t s = 0; s < t; s++) {
                    double v = ca[0] * b[s];
                    for (Py_ssize_t q = 1; q < d; q++)
                        v = v + ca[q] * b[q * t + s];
                    mr[2 * s + axis] = v + o;
                    sr[2 * s + axis] = (double)sm[axis * t + s];
                }
            }
        }
    }
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyMem_Free(order);
    for (size_t i = 0; i < sizeof(all) / sizeof(all[0]); i++)
        PyBuffer_Release(all[i]);
    return result;
}

/* The argmax loops are built for AVX-512 (x86-64-v4: target_clones takes arch= from GCC 12), AVX2 and
 * baseline x86-64,
 * and the loader picks one (GCC / clang target_clones): at 7 x 224 x 400 the baseline build's
 * compare-and-select over float and uint8 lanes runs 1.8 ms, the AVX2 one 0.25, the AVX-512 one 0.19.
 * Compare and select are exact in each. */
#if defined(__x86_64__) && !defined(__clang__) && defined(__GNUC__) && __GNUC__ >= 12
#define CLONES __attribute__((target_clones("arch=x86-64-v4", "avx2", "default")))
#elif defined(__x86_64__) && (defined(__clang__) ? __clang_major__ >= 14 : defined(__GNUC__))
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
        PyErr_SetString(PyExc_ValueError, "_tick.argmax: expected out uint8 (H * W), logits float32 (C <= 256, H, W)");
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
        PyErr_SetString(PyExc_ValueError, "_tick.normalise: expected out float32 (3, H, W), image uint8 (H, W, 3), "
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
    {"lookup", lookup, METH_VARARGS, "Fill a track window's world positions from its frames (see the module source)."},
    {"check", check, METH_VARARGS, "The all-good fast path of the output checks (see the module source)."},
    {"decode", decode, METH_VARARGS, "Rank every agent's modes and evaluate their means (see the module source)."},
    {"tracks", tracks, METH_VARARGS, "Gap-fill a track window and move it into the ego frame (see the module source)."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_tick",
                                    "Compiled tick loops for plop_runtime (each bit-identical to its NumPy form).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__tick(void) { return PyModule_Create(&module); }
