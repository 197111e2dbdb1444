/* The coarse SSD search of N features in one call: microservo.cosim.vision.ssd.coarse_minima's reference
 * (ssd.ssd_minimum_reference), the same sums in the same order, so the same minimum
 * (the tests hold the two equal; microservo.native.ssd_search is its wrapper).
 *
 * For each feature k: its float32 patch (ph x pw, row-major, the k-th of the stack) and its float32
 * template (t x t, template which[k] of the templates given). Every placement (x, y) of the template's
 * top-left pixel with border <= x <= pw - border - t and the same for y is evaluated as
 *
 *   d(r, c)  = (double)patch[y + r][x + c] - (double)template[r][c]     (exact for grey levels)
 *   acc(c)   = d(0, c)^2 + d(1, c)^2 + ... + d(t - 1, c)^2              (rows in order, each square rounded, then added)
 *   S(x, y)  = acc(0) + acc(1) + ... + acc(t - 1)                        (columns in order)
 *
 * in double, no fused multiply-add (ISO C mode, and no FMA target). The minimum is the first placement in
 * row-major order (y, then x) whose S is less than every earlier one (cv2.minMaxLoc's rule); a placement
 * whose S is NaN is never taken (the first placement if every S is NaN). Out: (x, y) per feature.
 * Returns 0, or -1 when the sizes leave no placement or exceed the kernel's buffers.
 *
 * Pruned, exactly: every acc(c) is >= 0, so S's running sum over the columns never decreases (IEEE
 * addition of a non-negative number). A guess at the minimum (the least SSD over four rows and four
 * columns of the template, in any order) is summed to the end, and its S bounds the search: a group of
 * four placements whose running sums all exceed that bound after the first column, the fourth, or any
 * fourth after, is left, since none can be the minimum or tie with it. Every S that is finished is the
 * same sum in the same order, so the minimum is the same; the guess only decides how much is left. The
 * first column is summed for four groups at a time (sixteen placements), whose sums are independent.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* four doubles, elementwise IEEE arithmetic (GCC and Clang vector extensions; two SSE2 halves without AVX) */
typedef double v4d __attribute__((vector_size(32)));
typedef float v4f __attribute__((vector_size(16)));

/* four doubles from p, any alignment (a macro: a function returning a vector would change the ABI) */
#define LOAD4(v, p) memcpy(&(v), (p), sizeof(v4d))

#define MAX_T 64
#define MAX_W 256

/* S's column sums acc(c) for c in [c0, c1) of the four placements at pd_row + x (the patch as doubles, rows
 * `stride` apart), added in order to s4 */
#define ADD_COLUMNS(s4, base, c0, c1)                                                                          \
    do {                                                                                                       \
        int c_ = (c0);                                                                                         \
        for (; c_ + 4 <= (c1); c_ += 4) {                                                                      \
            v4d a0 = zero, a1 = zero, a2 = zero, a3 = zero;                                                    \
            for (int r = 0; r < t; r++) {                                                                      \
                const double *row = (base) + (size_t)r * stride + c_, *tr = tmpl + r * t + c_;                 \
                v4d d0, d1, d2, d3;                                                                            \
                LOAD4(d0, row);                                                                                \
                LOAD4(d1, row + 1);                                                                            \
                LOAD4(d2, row + 2);                                                                            \
                LOAD4(d3, row + 3);                                                                            \
                d0 = d0 - tr[0];                                                                               \
                d1 = d1 - tr[1];                                                                               \
                d2 = d2 - tr[2];                                                                               \
                d3 = d3 - tr[3];                                                                               \
                a0 = a0 + d0 * d0;                                                                             \
                a1 = a1 + d1 * d1;                                                                             \
                a2 = a2 + d2 * d2;                                                                             \
                a3 = a3 + d3 * d3;                                                                             \
            }                                                                                                  \
            s4 = s4 + a0;                                                                                      \
            s4 = s4 + a1;                                                                                      \
            s4 = s4 + a2;                                                                                      \
            s4 = s4 + a3;                                                                                      \
        }                                                                                                      \
        for (; c_ < (c1); c_++) {                                                                              \
            v4d a0 = zero;                                                                                     \
            for (int r = 0; r < t; r++) {                                                                      \
                v4d d0;                                                                                        \
                LOAD4(d0, (base) + (size_t)r * stride + c_);                                                   \
                d0 = d0 - tmpl[r * t + c_];                                                                    \
                a0 = a0 + d0 * d0;                                                                             \
            }                                                                                                  \
            s4 = s4 + a0;                                                                                      \
        }                                                                                                      \
    } while (0)

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(MICROSERVO_NO_SIMD)
/* four doubles a step where the CPU has AVX2 (the same operations, so the same bits, either way) */
__attribute__((target_clones("avx2", "default")))
#endif
int ssd_minima(int n, int ph, int pw, const float *patches, const int64_t *which, const float *templates, int t,
               int border, int64_t *out)
{
    int x_hi = pw - border - t, y_hi = ph - border - t;
    if (t < 1 || t > MAX_T || border < 0 || x_hi < border || y_hi < border || x_hi - border + 1 > MAX_W) {
        return -1;
    }
    const int nx = x_hi - border + 1, ny = y_hi - border + 1;
    const int q[4] = {0, t / 4, t / 2, 3 * t / 4};  /* the candidate's sampled rows and columns */
    const v4d zero = {0.0, 0.0, 0.0, 0.0};
    double tmpl[MAX_T * MAX_T];
    const int stride = pw + 16;
    double *pd = calloc((size_t)ph * (size_t)stride, sizeof(double));  /* the padding stays zero */
    if (pd == NULL) {
        return -1;
    }
    for (int k = 0; k < n; k++) {
        const float *p = patches + (size_t)k * (size_t)ph * (size_t)pw;
        const float *tf = templates + (size_t)which[k] * (size_t)t * (size_t)t;
        for (int i = 0; i < t * t; i++) {
            tmpl[i] = (double)tf[i];
        }
        /* the patch as doubles (exact), each row followed by the 16 zero columns the last groups read */
        for (int r = 0; r < ph; r++) {
            const float *src = p + (size_t)r * pw;
            double *dst = pd + (size_t)r * stride;
            int i = 0;
            for (; i + 4 <= pw; i += 4) {
                v4f f4;
                memcpy(&f4, src + i, sizeof f4);
                v4d d4 = __builtin_convertvector(f4, v4d);
                memcpy(dst + i, &d4, sizeof d4);
            }
            for (; i < pw; i++) {
                dst[i] = (double)src[i];
            }
        }
        /* the candidate: the least (not NaN) SSD over four rows and four columns of the template (a guess at
         * the minimum, summed in any order: it only sets the bound) */
        int cx = -1, cy = -1;
        double cmin = 0.0;
        for (int y = 0; y < ny; y++) {
            for (int x0 = 0; x0 < nx; x0 += 4) {
                v4d h0 = zero, h1 = zero, h2 = zero, h3 = zero;
                const double *base = pd + (size_t)(border + y) * stride + border + x0;
                for (int i = 0; i < 4; i++) {
                    const double *row = base + (size_t)q[i] * stride, *tr = tmpl + q[i] * t;
                    v4d d0, d1, d2, d3;
                    LOAD4(d0, row + q[0]);
                    LOAD4(d1, row + q[1]);
                    LOAD4(d2, row + q[2]);
                    LOAD4(d3, row + q[3]);
                    d0 = d0 - tr[q[0]];
                    d1 = d1 - tr[q[1]];
                    d2 = d2 - tr[q[2]];
                    d3 = d3 - tr[q[3]];
                    h0 = h0 + d0 * d0;
                    h1 = h1 + d1 * d1;
                    h2 = h2 + d2 * d2;
                    h3 = h3 + d3 * d3;
                }
                v4d s4 = (h0 + h1) + (h2 + h3);
                for (int j = 0; j < 4 && x0 + j < nx; j++) {
                    if (s4[j] == s4[j] && (cx < 0 || s4[j] < cmin)) {
                        cmin = s4[j];
                        cx = x0 + j;
                        cy = y;
                    }
                }
            }
        }
        /* the candidate's S (the same sum as the search below finishes): the bound */
        double best = 0.0;
        int64_t bx = border, by = border;
        int have = 0;
        if (cx >= 0) {
            int x0 = cx / 4 * 4, j = cx - x0;
            v4d s4 = zero;
            const double *base = pd + (size_t)(border + cy) * stride + border + x0;
            ADD_COLUMNS(s4, base, 0, t);
            if (s4[j] == s4[j]) {
                best = s4[j];
                bx = border + cx;
                by = border + cy;
                have = 1;
            }
        }
        /* every placement in row-major order, a group of four left once all its running sums exceed the
         * bound: checked after the first column, the fourth, then every four. The first column of four
         * groups at a time (four independent sums: each column's additions over the rows are a chain) */
        for (int y = 0; y < ny; y++) {
            const double *row_base = pd + (size_t)(border + y) * stride + border;
            for (int g0 = 0; g0 < nx; g0 += 16) {
                v4d a[4];
                {
                    v4d a0 = zero, a1 = zero, a2 = zero, a3 = zero;
                    const double *row = row_base + g0;
                    for (int r = 0; r < t; r++, row += stride) {
                        const double tv = tmpl[r * t];
                        v4d d0, d1, d2, d3;
                        LOAD4(d0, row);
                        LOAD4(d1, row + 4);
                        LOAD4(d2, row + 8);
                        LOAD4(d3, row + 12);
                        d0 = d0 - tv;
                        d1 = d1 - tv;
                        d2 = d2 - tv;
                        d3 = d3 - tv;
                        a0 = a0 + d0 * d0;
                        a1 = a1 + d1 * d1;
                        a2 = a2 + d2 * d2;
                        a3 = a3 + d3 * d3;
                    }
                    a[0] = a0;
                    a[1] = a1;
                    a[2] = a2;
                    a[3] = a3;
                }
                const int ng = nx - g0 >= 16 ? 4 : (nx - g0 + 3) / 4;
                for (int g = 0; g < ng; g++) {
                    const int x0 = g0 + 4 * g;
                    const int nv = nx - x0 < 4 ? nx - x0 : 4;
                    v4d s4 = zero;
                    s4 = s4 + a[g];
                    const double *base = row_base + x0;
                    int c = 1, left = 0;
                    for (;;) {
                        if (have && c < t) {
                            left = 1;
                            for (int j = 0; j < nv; j++) {
                                left &= s4[j] > best;
                            }
                            if (left) {
                                break;
                            }
                        }
                        if (c >= t) {
                            break;
                        }
                        int c_next = c < 4 ? 4 : c + 4;
                        if (c_next > t) {
                            c_next = t;
                        }
                        ADD_COLUMNS(s4, base, c, c_next);
                        c = c_next;
                    }
                    if (left) {
                        continue;
                    }
                    for (int j = 0; j < nv; j++) {
                        double sv = s4[j];
                        int64_t px = border + x0 + j, py = border + y;
                        if (sv == sv && (!have || sv < best || (sv == best && (py < by || (py == by && px < bx))))) {
                            best = sv;
                            bx = px;
                            by = py;
                            have = 1;
                        }
                    }
                }
            }
        }
        out[2 * k] = bx;
        out[2 * k + 1] = by;
    }
    free(pd);
    return 0;
}
