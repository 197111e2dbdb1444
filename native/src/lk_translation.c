/* Translation IC-LK of N templates, each in its own image patch: the loop of
 * microservo.cosim.vision.lk.refine_translation (its SSD case) in one call.
 *
 * Every operation is the one the Python loop makes, in the same order, so that the result is
 * the same bits (the tests hold the two equal; microservo.native.lk_translation is its wrapper):
 *
 *   warped  cv2.getRectSubPix of a float32 patch at (x, y): the centre cast to float, less
 *           (t - 1) / 2 in float, floor, weights a11 = (1 - a)(1 - b), a12 = a (1 - b),
 *           a21 = (1 - a) b, a22 = a b in float, and per pixel
 *           fma(p11, a22, fma(p10, a21, fma(p01, a12, p00 a11))) in float;
 *   e       warped - template in double;
 *   dp      np.matmul(gain (2, P), e (P, 1)): each row as two interleaved running sums (even and
 *           odd pixels, from 0), added at the end;
 *   res     np.einsum("np,np->n", e, e) / P: two lanes, blocks of eight pixels summed into each
 *           lane from the last pair of the block to the first (a * b + acc, not fused), the
 *           lanes added at the end; then / P;
 *           (dp's and res's six running sums made in one pass over e, each in the order above);
 *   stop    |dp|^2 = dx dx + dy dy under tolerance^2: converged; on the first iteration with
 *           use_first, max(|dx|, |dy|) > first_step or res > first_residual: given up.
 *
 * Units as in lk.py: positions in pixels (column, row) of the patch, grey levels.
 * Returns 0, or -1 when a sample's float-rounded corner left the block getRectSubPix reads
 * without its border path (the caller then runs the Python loop).
 */
#include <math.h>
#include <stddef.h>
#include <stdlib.h>

#if defined(__GNUC__) && !defined(__clang__)
/* the sampling loop vectorized (O3: IEEE arithmetic either way, no sum reordered without -ffast-math), for
 * this file only (it is included by track_step.c) */
#pragma GCC push_options
#pragma GCC optimize("O3")
#endif

static inline int subpix(const float *patch, int pw, int ph, double x, double y, int t, double *warped_minus_t,
                  const double *tmpl)
{
    float cx = (float)x, cy = (float)y;
    float half = (float)(t - 1) * 0.5f;
    cx -= half;
    cy -= half;
    float fx = floorf(cx), fy = floorf(cy);
    int ix = (int)fx, iy = (int)fy;
    if (ix < 0 || ix >= pw - t || iy < 0 || iy >= ph - t) {
        return -1;
    }
    float a = cx - fx, b = cy - fy;
    float a11 = (1.f - a) * (1.f - b), a12 = a * (1.f - b), a21 = (1.f - a) * b, a22 = a * b;
    for (int r = 0; r < t; r++) {
        const float *s0 = patch + (size_t)(iy + r) * pw + ix;
        const float *s1 = s0 + pw;
        for (int c = 0; c < t; c++) {
            float v = s0[c] * a11;
            v = fmaf(s0[c + 1], a12, v);
            v = fmaf(s1[c], a21, v);
            v = fmaf(s1[c + 1], a22, v);
            warped_minus_t[r * t + c] = (double)v - tmpl[r * t + c];
        }
    }
    return 0;
}

/* dp and res's sums of one feature in one pass over e (six independent running sums, each added in its
 * own order as the header says: the gain rows' even and odd pixels from 0, the squares' two lanes in
 * blocks of eight from the block's last pair to its first) */
static void lk_sums(const double *gx, const double *gy, const double *e, int p, double *dx, double *dy, double *sq)
{
    double x0 = 0.0, x1 = 0.0, y0 = 0.0, y1 = 0.0, l0 = 0.0, l1 = 0.0;
    int i = 0;
    for (; p - i >= 8; i += 8) {
        for (int k = i; k < i + 8; k += 2) {
            x0 += gx[k] * e[k];
            x1 += gx[k + 1] * e[k + 1];
            y0 += gy[k] * e[k];
            y1 += gy[k + 1] * e[k + 1];
        }
        l0 = e[i + 6] * e[i + 6] + l0;
        l1 = e[i + 7] * e[i + 7] + l1;
        l0 = e[i + 4] * e[i + 4] + l0;
        l1 = e[i + 5] * e[i + 5] + l1;
        l0 = e[i + 2] * e[i + 2] + l0;
        l1 = e[i + 3] * e[i + 3] + l1;
        l0 = e[i] * e[i] + l0;
        l1 = e[i + 1] * e[i + 1] + l1;
    }
    for (int k = i; k < p; k += 2) {
        l0 = e[k] * e[k] + l0;
        l1 = (k + 1 < p ? e[k + 1] * e[k + 1] : 0.0) + l1;
    }
    for (; i + 1 < p; i += 2) {
        x0 += gx[i] * e[i];
        x1 += gx[i + 1] * e[i + 1];
        y0 += gy[i] * e[i];
        y1 += gy[i + 1] * e[i + 1];
    }
    if (i < p) {
        x0 += gx[i] * e[i];
        y0 += gy[i] * e[i];
    }
    *dx = x0 + x1;
    *dy = y0 + y1;
    *sq = l0 + l1;
}

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(MICROSERVO_NO_SIMD)
/* the FMA instruction where the CPU has it (libm's exact fmaf otherwise, several times slower): the same
 * bits either way */
__attribute__((target_clones("fma", "default")))
#endif
/* patches (n, ph, pw) float32; templates (n, t*t) and gains (n, 2, t*t) double; c (n, 2) in/out;
 * res (n) out (NaN where not inside); flags (3 n) out: inside, converged, and scratch. */
int lk_translation(int n, int ph, int pw, int t, const float *patches, const double *templates,
                   const double *gains, double *c, int iterations, double tolerance_px, int border_px,
                   int use_first, double first_step_px, double first_residual, double *res, unsigned char *flags)
{
    int p = t * t;
    unsigned char *inside = flags, *conv = flags + n, *active = flags + 2 * n;
    double *scratch = malloc(sizeof(double) * (size_t)p);
    if (!scratch) {
        return -1;
    }
    double half = (t - 1) / 2.0;
    int lo = border_px, hi_x = pw - 1 - border_px - t, hi_y = ph - 1 - border_px - t;
    double tol2 = tolerance_px * tolerance_px;
    int n_active = n;
    for (int j = 0; j < n; j++) {
        inside[j] = 1;
        conv[j] = 0;
        active[j] = 1;
        res[j] = NAN;
    }
    for (int it = 0; it < iterations && n_active > 0; it++) {
        int sampled = 0;
        for (int j = 0; j < n; j++) {
            if (!active[j]) {
                continue;
            }
            double x = c[2 * j], y = c[2 * j + 1];
            double fx = floor(x - half), fy = floor(y - half);
            if (!(lo <= fx && fx <= hi_x && lo <= fy && fy <= hi_y)) {
                inside[j] = 0;
                active[j] = 0;
                continue;
            }
            if (subpix(patches + (size_t)j * ph * pw, pw, ph, x, y, t, scratch, templates + (size_t)j * p) != 0) {
                free(scratch);
                return -1;
            }
            sampled++;
            const double *g = gains + (size_t)j * 2 * p;
            double dx, dy, r;
            lk_sums(g, g + p, scratch, p, &dx, &dy, &r);
            r /= p;
            res[j] = r;
            c[2 * j] -= dx;
            c[2 * j + 1] -= dy;
            if (dx * dx + dy * dy < tol2) {
                conv[j] = 1;
                active[j] = 0;
            } else if (it == 0 && use_first) {
                double m = fabs(dx), ay = fabs(dy);  /* Python's max(|dx|, |dy|) */
                if (ay > m) {
                    m = ay;
                }
                if (m > first_step_px || r > first_residual) {
                    active[j] = 0;
                }
            }
        }
        if (!sampled) {
            break;
        }
        n_active = 0;
        for (int j = 0; j < n; j++) {
            n_active += active[j];
        }
    }
    for (int j = 0; j < n; j++) {
        if (!inside[j]) {
            res[j] = NAN;
        }
    }
    free(scratch);
    return 0;
}

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
