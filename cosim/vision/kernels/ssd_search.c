/* The coarse SSD search of N features in one call: microservo.cosim.vision.ssd.coarse_minima's reference
 * (ssd.ssd_minimum_reference), the same sums in the same order, so the same minimum
 * (microservo.cosim.vision.ssd_native checks that on this machine before using it).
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
 * addition of a non-negative number). A first pass sums the first four columns of every placement; the
 * placement with the least such sum is summed to the end, and its S bounds the search: in the second pass a
 * group of four placements whose running sums all exceed that bound is left, since none can be the minimum
 * or tie with it. Every S that is finished is the same sum in the same order, so the minimum is the same.
 */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* four doubles, elementwise IEEE arithmetic (GCC and Clang vector extensions; two SSE2 halves without AVX) */
typedef double v4d __attribute__((vector_size(32)));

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

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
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
    const int nx = x_hi - border + 1, ny = y_hi - border + 1, nxp = (nx + 3) / 4 * 4;
    const int c1 = t < 4 ? t : 4;  /* the first pass's columns */
    const v4d zero = {0.0, 0.0, 0.0, 0.0};
    double tmpl[MAX_T * MAX_T];
    const int stride = pw + 4;
    double *pd = malloc(sizeof(double) * (size_t)ph * (size_t)stride);
    double *part = malloc(sizeof(double) * (size_t)ny * (size_t)nxp);  /* the first pass's running sums */
    if (pd == NULL || part == NULL) {
        free(pd);
        free(part);
        return -1;
    }
    for (int k = 0; k < n; k++) {
        const float *p = patches + (size_t)k * (size_t)ph * (size_t)pw;
        const float *tf = templates + (size_t)which[k] * (size_t)t * (size_t)t;
        for (int i = 0; i < t * t; i++) {
            tmpl[i] = (double)tf[i];
        }
        /* the patch as doubles, each row padded by the 3 columns the last group of four placements reads */
        for (int r = 0; r < ph; r++) {
            for (int i = 0; i < pw; i++) {
                pd[(size_t)r * stride + i] = (double)p[(size_t)r * pw + i];
            }
            for (int i = pw; i < stride; i++) {
                pd[(size_t)r * stride + i] = 0.0;
            }
        }
        /* pass 1: the first c1 columns of every placement; its least (not NaN) sum, the candidate */
        int cx = -1, cy = -1;
        double cmin = 0.0;
        for (int y = 0; y < ny; y++) {
            for (int x0 = 0; x0 < nx; x0 += 4) {
                v4d s4 = zero;
                const double *base = pd + (size_t)(border + y) * stride + border + x0;
                ADD_COLUMNS(s4, base, 0, c1);
                memcpy(part + (size_t)y * nxp + x0, &s4, sizeof s4);
                for (int j = 0; j < 4 && x0 + j < nx; j++) {
                    if (s4[j] == s4[j] && (cx < 0 || s4[j] < cmin)) {
                        cmin = s4[j];
                        cx = x0 + j;
                        cy = y;
                    }
                }
            }
        }
        /* the candidate's S (the same sum as pass 2 would finish): the bound */
        double best = 0.0;
        int64_t bx = border, by = border;
        int have = 0;
        if (cx >= 0) {
            int x0 = cx / 4 * 4, j = cx - x0;
            v4d s4;
            memcpy(&s4, part + (size_t)cy * nxp + x0, sizeof s4);
            const double *base = pd + (size_t)(border + cy) * stride + border + x0;
            ADD_COLUMNS(s4, base, c1, t);
            if (s4[j] == s4[j]) {
                best = s4[j];
                bx = border + cx;
                by = border + cy;
                have = 1;
            }
        }
        /* pass 2: every placement in row-major order, a group of four left once all its sums exceed the bound */
        for (int y = 0; y < ny; y++) {
            for (int x0 = 0; x0 < nx; x0 += 4) {
                const int nv = nx - x0 < 4 ? nx - x0 : 4;
                v4d s4;
                memcpy(&s4, part + (size_t)y * nxp + x0, sizeof s4);
                const double *base = pd + (size_t)(border + y) * stride + border + x0;
                int c = c1, left = 0;
                while (c < t) {
                    if (have) {
                        left = 1;
                        for (int j = 0; j < nv; j++) {
                            left &= s4[j] > best;
                        }
                        if (left) {
                            break;
                        }
                    }
                    int c_next = c + 4 <= t ? c + 4 : t;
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
        out[2 * k] = bx;
        out[2 * k + 1] = by;
    }
    free(pd);
    free(part);
    return 0;
}
