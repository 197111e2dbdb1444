/* One frame of the tracker's usual setting in one call: microservo.cosim.vision.tracker.SSDTracker's frame step
 * (single level, SSD, translation, LK from the prediction first) for N windows of one size
 * (microservo.native.track_step is its wrapper; the tests hold the two equal).
 *
 *   windows  each window's pixels read from its source (8- or 16-bit, float32 or float64 grey levels) at an
 *            element offset, rows `stride` elements apart, as float32 (SSDTracker._smooth's astype);
 *   smooth   with taps: the windows stacked vertically, smoothed as one image by cv2.GaussianBlur's 5-tap
 *            separable filter, border reflect-101 (below); without: the caller gives them smoothed;
 *   LK       lk_translation.c from the prediction (its first-step rule, `first_iterations` at most);
 *   accept   inside, converged, residual <= accept_residual and max(|dx|, |dy|) <= radius from the
 *            start (the tracker's rule on floats: a NaN residual fails it);
 *   search   for the rest, ssd_search.c's minimum over the placements `search_border` inside each edge,
 *            its template centre (x + (t - 1) / 2, y + (t - 1) / 2) the start of lk_translation.c with
 *            `iterations` at most and no first-step rule; its centre, residual and `inside` are kept.
 *
 * The smoothing, as OpenCV's float32 row and column filters compute a symmetric 5-tap kernel k0 (centre),
 * k1, k2 (float, cv2.getGaussianKernel's): a row pass, then a column pass over its rows, each
 *
 *   row    fma(x[-2] + x[2], k2, fma(x[0], k0, (x[-1] + x[1]) * k1)), except the last column of a row
 *          whose columns past the last whole block of 8 are odd in number: ((k0 x[0]) + k1 (x[1] + x[-1]))
 *          + k2 (x[2] + x[-2]), nothing fused;
 *   column fma(y[2] + y[-2], k2, fma(y[1] + y[-1], k1, fma(y[0], k0, 0))) in the columns of the whole
 *          blocks of 8, ((k0 y[0] + 0) + k1 (y[1] + y[-1])) + k2 (y[2] + y[-2]), nothing fused, past them;
 *
 * (the vector loops of 8 lanes and the scalar tails of OpenCV's SymmRowSmallFilter and SymmColumnFilter as
 * built for AVX2): the tests check that they give cv2.GaussianBlur's bits where OpenCV runs its AVX2 code.
 *
 * Out (track_step, below): each feature's position (its window's origin + its centre + its offset), residual
 * and lost flag, and the windows; how many features took the search and how many are lost. Returns 0; -1
 * when a sample left the block LK reads without getRectSubPix's border path, or the search's sizes are not
 * the kernel's (the caller then takes the multi-call path); -2 when out of memory; -3 when a window
 * reaches outside the frame (the general path: that feature is lost).
 */
#include "lk_translation.c"
#include "ssd_search.c"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize("O3")
#endif

enum { SRC_U8 = 0, SRC_U16 = 1, SRC_F32 = 2, SRC_F64 = 3 };

static inline void load_row(const void *restrict src, int kind, ptrdiff_t at, int w, float *restrict out)
{
    switch (kind) {
    case SRC_U8: {
        const uint8_t *s = (const uint8_t *)src + at;
        for (int i = 0; i < w; i++) {
            out[i] = (float)s[i];
        }
        break;
    }
    case SRC_U16: {
        const uint16_t *s = (const uint16_t *)src + at;
        for (int i = 0; i < w; i++) {
            out[i] = (float)s[i];
        }
        break;
    }
    case SRC_F32:
        memcpy(out, (const float *)src + at, sizeof(float) * (size_t)w);
        break;
    default: {
        const double *s = (const double *)src + at;
        for (int i = 0; i < w; i++) {
            out[i] = (float)s[i];
        }
        break;
    }
    }
}

/* reflect-101 of column or row i in [-2, n + 2) */
static inline int reflect101(int i, int n)
{
    return i < 0 ? -i : (i >= n ? 2 * n - 2 - i : i);
}

static inline void row_pass(const float *restrict x, float *restrict out, int w, float k0, float k1, float k2)
{
    int wv = w / 8 * 8;
    int last_single = (w - wv) % 2 == 1 ? w - 1 : -1;
    int lo = w < 2 ? w : 2, hi = w - 2 > lo ? w - 2 : lo;
    for (int i = 0; i < lo; i++) {
        float a2 = x[reflect101(i - 2, w)], a1 = x[reflect101(i - 1, w)], b1 = x[reflect101(i + 1, w)],
              b2 = x[reflect101(i + 2, w)];
        out[i] = i == last_single ? (k0 * x[i] + k1 * (b1 + a1)) + k2 * (b2 + a2)
                                  : fmaf(a2 + b2, k2, fmaf(x[i], k0, (a1 + b1) * k1));
    }
    for (int i = lo; i < hi; i++) {
        out[i] = fmaf(x[i - 2] + x[i + 2], k2, fmaf(x[i], k0, (x[i - 1] + x[i + 1]) * k1));
    }
    for (int i = hi; i < w; i++) {
        float a2 = x[reflect101(i - 2, w)], a1 = x[reflect101(i - 1, w)], b1 = x[reflect101(i + 1, w)],
              b2 = x[reflect101(i + 2, w)];
        out[i] = i == last_single ? (k0 * x[i] + k1 * (b1 + a1)) + k2 * (b2 + a2)
                                  : fmaf(a2 + b2, k2, fmaf(x[i], k0, (a1 + b1) * k1));
    }
}

static inline void column_pass(const float *restrict m2, const float *restrict m1, const float *restrict c,
                               const float *restrict p1, const float *restrict p2, float *restrict out, int w,
                               float k0, float k1, float k2)
{
    int wv = w / 8 * 8;
    for (int i = 0; i < wv; i++) {
        float s = fmaf(c[i], k0, 0.0f);
        s = fmaf(p1[i] + m1[i], k1, s);
        out[i] = fmaf(p2[i] + m2[i], k2, s);
    }
    for (int i = wv; i < w; i++) {
        float s = k0 * c[i] + 0.0f;
        s = s + k1 * (p1[i] + m1[i]);
        out[i] = s + k2 * (p2[i] + m2[i]);
    }
}

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(MICROSERVO_NO_SIMD)
/* the FMA instruction where the CPU has it (libm's exact fmaf otherwise): the same bits either way */
__attribute__((target_clones("fma", "default")))
#endif
/* The n windows (rows h, columns w) of src at offsets[k], rows `stride` apart, as float32 stacked in out
 * (n h, w); smoothed when taps is not NULL (k0, k1, k2). Returns 0, or -2 when out of memory. */
int read_windows(int n, int h, int w, const void *src, int kind, const int64_t *offsets, int64_t stride,
                 const float *taps, float *out)
{
    if (taps == NULL) {
        for (int k = 0; k < n; k++) {
            for (int r = 0; r < h; r++) {
                load_row(src, kind, (ptrdiff_t)(offsets[k] + r * stride), w, out + ((size_t)k * h + r) * w);
            }
        }
        return 0;
    }
    int rows = n * h;
    if (w < 3 || rows < 3) {  /* reflect-101 of two pixels needs three */
        return -1;
    }
    float *rowf = malloc(sizeof(float) * (size_t)rows * (size_t)w);
    float *line = malloc(sizeof(float) * (size_t)w);
    if (rowf == NULL || line == NULL) {
        free(rowf);
        free(line);
        return -2;
    }
    float k0 = taps[0], k1 = taps[1], k2 = taps[2];
    for (int k = 0; k < n; k++) {
        for (int r = 0; r < h; r++) {
            load_row(src, kind, (ptrdiff_t)(offsets[k] + r * stride), w, line);
            row_pass(line, rowf + ((size_t)k * h + r) * w, w, k0, k1, k2);
        }
    }
    for (int r = 0; r < rows; r++) {
        const float *m2 = rowf + (size_t)reflect101(r - 2, rows) * w, *m1 = rowf + (size_t)reflect101(r - 1, rows) * w;
        const float *p1 = rowf + (size_t)reflect101(r + 1, rows) * w, *p2 = rowf + (size_t)reflect101(r + 2, rows) * w;
        column_pass(m2, m1, rowf + (size_t)r * w, p1, p2, out + (size_t)r * w, w, k0, k1, k2);
    }
    free(rowf);
    free(line);
    return 0;
}

/* The arguments of track_step (below) as one struct: one ctypes argument per call. */
struct track_args {
    int64_t n, h, w, t, kind, stride, mode, first_iterations, iterations, border_px, search_border, rows, cols, margin;
    double tolerance_px, first_step_px, first_residual, accept_residual, radius_px, lost_residual;
    const void *src;
    const double *centres, *offsets;
    const float *taps;
    float *patches;
    const double *templates, *gains;
    const float *search_templates;
    double *out;
    unsigned char *flags;
    int64_t *wins;
    int64_t searched, lost;
};

/* The frame step (file header), from the predicted template centres to the tracker's result.
 *
 * Its arguments are one struct track_args (named fields; microservo.native.track_step mirrors it as a
 * ctypes.Structure): the sizes and settings, the buffers, and two counts out (searched, lost).
 *
 * Window j (SSDTracker._raw_windows) has its top-left pixel at x0 = rint(cx - (t - 1) / 2) - margin (likewise
 * y0) and is w x h; its LK starts at the centre less (x0, y0). mode 0: src is the frame (rows `stride` apart;
 * a window reaching outside it returns -3); mode 1: src is the stack of the windows (n h rows of w); mode 2:
 * patches holds the windows already smoothed. taps: smooth (else converted only).
 *
 * centres (n, 2) and offsets (n, 2: feature less template centre) double in; out (n, 6) double: position
 * (x0 + cx + offset x, likewise y), residual, 0, 1, 1 (angle, scale, gain); flags (4 n) out: lost (not
 * inside, or residual not <= lost_residual), inside, and scratch; wins (n, 4) int64 out: the windows. */
int track_step(struct track_args *a)
{
    int n = (int)a->n, h = (int)a->h, w = (int)a->w, t = (int)a->t, kind = (int)a->kind;
    int64_t stride = a->stride, rows = a->rows, cols = a->cols, margin = a->margin;
    int mode = (int)a->mode, first_iterations = (int)a->first_iterations, iterations = (int)a->iterations;
    int border_px = (int)a->border_px, search_border = (int)a->search_border;
    double tolerance_px = a->tolerance_px, first_step_px = a->first_step_px, first_residual = a->first_residual;
    double accept_residual = a->accept_residual, radius_px = a->radius_px, lost_residual = a->lost_residual;
    const void *src = a->src;
    const double *centres = a->centres, *offsets = a->offsets, *templates = a->templates, *gains = a->gains;
    const float *taps = a->taps, *search_templates = a->search_templates;
    float *patches = a->patches;
    double *out = a->out;
    unsigned char *flags = a->flags;
    int64_t *wins = a->wins;
    double half = (t - 1) / 2.0;
    for (int j = 0; j < n; j++) {
        double x = nearbyint(centres[2 * j] - half), y = nearbyint(centres[2 * j + 1] - half);
        if (!(fabs(x) < 4.0e18 && fabs(y) < 4.0e18)) {  /* not a window an int64 holds: the Python path */
            return -3;
        }
        int64_t x0 = (int64_t)x - margin, y0 = (int64_t)y - margin;
        if (mode == 0 && (x0 < 0 || y0 < 0 || x0 + w > cols || y0 + h > rows)) {
            return -3;
        }
        wins[4 * j] = x0;
        wins[4 * j + 1] = y0;
        wins[4 * j + 2] = w;
        wins[4 * j + 3] = h;
    }
    if (mode != 2) {
        int64_t *at = malloc(sizeof(int64_t) * (size_t)n);
        if (at == NULL) {
            return -2;
        }
        for (int j = 0; j < n; j++) {
            at[j] = mode == 0 ? wins[4 * j + 1] * stride + wins[4 * j] : (int64_t)j * h * w;
        }
        int got = read_windows(n, h, w, src, kind, at, mode == 0 ? stride : w, taps, patches);
        free(at);
        if (got != 0) {
            return got;
        }
    }
    int p = t * t;
    double *c = malloc(sizeof(double) * 4 * (size_t)n), *res = malloc(sizeof(double) * (size_t)n);
    if (c == NULL || res == NULL) {
        free(c);
        free(res);
        return -2;
    }
    double *starts = c + 2 * n;
    for (int j = 0; j < n; j++) {
        c[2 * j] = starts[2 * j] = centres[2 * j] - (double)wins[4 * j];
        c[2 * j + 1] = starts[2 * j + 1] = centres[2 * j + 1] - (double)wins[4 * j + 1];
    }
    unsigned char *inside = flags + n, *conv = flags + 2 * n;
    if (lk_translation(n, h, w, t, patches, templates, gains, c, first_iterations, tolerance_px, border_px, 1,
                       first_step_px, first_residual, res, inside) != 0) {
        free(c);
        free(res);
        return -1;
    }
    int64_t count = 0, n_lost = 0;
    for (int j = 0; j < n; j++) {
        double dx = fabs(c[2 * j] - starts[2 * j]), dy = fabs(c[2 * j + 1] - starts[2 * j + 1]);
        double m = dy > dx ? dy : dx;  /* Python's max(|dx|, |dy|) */
        if (!(inside[j] && conv[j] && res[j] <= accept_residual && m <= radius_px)) {
            count++;
            int64_t which = j, at[2];
            const float *pj = patches + (size_t)j * h * w;
            if (ssd_minima(1, h, w, pj, &which, search_templates, t, search_border, at) != 0) {
                free(c);
                free(res);
                return -1;
            }
            double cj[2] = {(double)at[0] + half, (double)at[1] + half}, rj;
            unsigned char fj[3];
            if (lk_translation(1, h, w, t, pj, templates + (size_t)j * p, gains + (size_t)j * 2 * p, cj, iterations,
                               tolerance_px, border_px, 0, 0.0, INFINITY, &rj, fj) != 0) {
                free(c);
                free(res);
                return -1;
            }
            c[2 * j] = cj[0];
            c[2 * j + 1] = cj[1];
            res[j] = rj;
            inside[j] = fj[0];
        }
        double *o = out + 6 * j;
        o[0] = ((double)wins[4 * j] + c[2 * j]) + offsets[2 * j];
        o[1] = ((double)wins[4 * j + 1] + c[2 * j + 1]) + offsets[2 * j + 1];
        o[2] = res[j];
        o[3] = 0.0;
        o[4] = 1.0;
        o[5] = 1.0;
        flags[j] = !inside[j] || !(res[j] <= lost_residual);
        n_lost += flags[j];
    }
    free(c);
    free(res);
    a->searched = count;
    a->lost = n_lost;
    return 0;
}
