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
    int nx = x_hi - border + 1;
    double ssd[MAX_W + 4], tmpl[MAX_T * MAX_T];
    const int stride = pw + 4;
    double *pd = malloc(sizeof(double) * (size_t)ph * (size_t)stride);
    if (pd == NULL) {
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
        double best = 0.0;
        int64_t bx = border, by = border;
        int have = 0;
        for (int y = border; y <= y_hi; y++) {
            /* four placements at a time (the row padded), each S built column by column, each column's sum
             * row by row; four columns' sums at once (independent, so their adds overlap), added in order */
            for (int x0 = 0; x0 < nx; x0 += 4) {
                v4d s4 = {0.0, 0.0, 0.0, 0.0};
                int c = 0;
                for (; c + 4 <= t; c += 4) {
                    v4d a0 = {0.0, 0.0, 0.0, 0.0}, a1 = a0, a2 = a0, a3 = a0;
                    for (int r = 0; r < t; r++) {
                        const double *row = pd + (size_t)(y + r) * stride + border + x0 + c, *tr = tmpl + r * t + c;
                        v4d d0, d1, d2, d3;
                        LOAD4(d0, row);
                        LOAD4(d1, row + 1);
                        LOAD4(d2, row + 2);
                        LOAD4(d3, row + 3);
                        d0 = d0 - tr[0];
                        d1 = d1 - tr[1];
                        d2 = d2 - tr[2];
                        d3 = d3 - tr[3];
                        a0 = a0 + d0 * d0;
                        a1 = a1 + d1 * d1;
                        a2 = a2 + d2 * d2;
                        a3 = a3 + d3 * d3;
                    }
                    s4 = s4 + a0;
                    s4 = s4 + a1;
                    s4 = s4 + a2;
                    s4 = s4 + a3;
                }
                for (; c < t; c++) {
                    v4d a0 = {0.0, 0.0, 0.0, 0.0};
                    for (int r = 0; r < t; r++) {
                        v4d d0;
                        LOAD4(d0, pd + (size_t)(y + r) * stride + border + x0 + c);
                        d0 = d0 - tmpl[r * t + c];
                        a0 = a0 + d0 * d0;
                    }
                    s4 = s4 + a0;
                }
                memcpy(ssd + x0, &s4, sizeof s4);
            }
            for (int i = 0; i < nx; i++) {
                double s = ssd[i];
                if (s == s && (!have || s < best)) {
                    best = s;
                    bx = border + i;
                    by = y;
                    have = 1;
                }
            }
        }
        out[2 * k] = bx;
        out[2 * k + 1] = by;
    }
    free(pd);
    return 0;
}
