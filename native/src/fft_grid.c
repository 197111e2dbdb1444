/* The "fft" focus measure of every patch of a stride grid of every frame, in one call:
 * microservo.cosim.vision.focus._fft_grid_sums's sums in its order, so the same numbers (the tests hold
 * the two equal; microservo.native.fft_grid is its wrapper).
 *
 * Float32 throughout, every product rounded then added (no fused multiply-add: ISO C, no FMA target),
 * for frames P (h x wi) of a stack, window w, stride s, the transform T (m x w, T[a][n]: m coefficients of
 * w pixels), the band weights WT and the mean's transform U (both m x m, flattened (b, a): WT[b m + a]):
 *
 *   stage 1  Z[y][j][b] = sum_n P[y][j s + n] T[b][n]            n = 0 .. w-1 in order, from 0
 *   stage 2  Y[a][b]    = sum_r Z[i s + r][j][b] T[a][r]         r = 0 .. w-1 in order, from 0
 *   energy   D = Y[a][b] - Y[0][0] U[b][a];  A[b] = sum_a (D D) WT[b][a]   a = 0 .. m-1 in order, from 0
 *            F[i][j] = sum_b A[b]                                 b = 0 .. m-1 in order, from 0
 *
 * for the patch of top-left (j s, i s). Returns 0, or -1 when the sizes are outside the kernel's
 * limits (no output written: the caller takes the numpy path).
 */
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#define MAX_WIN 64

/* eight floats, elementwise IEEE arithmetic (GCC and Clang vector extensions; two SSE halves without AVX) */
typedef float v8f __attribute__((vector_size(32)));
#define LOADV(v, p) memcpy(&(v), (p), sizeof(v8f))
#define STOREV(p, v) memcpy((p), &(v), sizeof(v8f))

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(MICROSERVO_NO_SIMD)
/* eight floats a step where the CPU has AVX2 (the same operations, so the same bits, either way) */
#define CLONES __attribute__((target_clones("avx2", "default")))
#else
#define CLONES
#endif

#if defined(__GNUC__)
#define INLINE static inline __attribute__((always_inline))
#else
#define INLINE static inline
#endif

/* Both stages' products, 16 lanes (two vectors) wide: o[c][0..15] = sum_i s_c[i] v[i][0..15] for the four
 * scalar streams s_0..s_3 (stride 1) against one vector stream v (rows vstride apart), each sum i = 0 .. n-1
 * in order from 0; the four sums kept apart (registers), so their adds overlap. */
INLINE void sums4(const float *s0, const float *s1, const float *s2, const float *s3, const float *v, size_t vstride,
                  int n, float *o)
{
    const v8f zero = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    v8f a0 = zero, b0 = zero, a1 = zero, b1 = zero, a2 = zero, b2 = zero, a3 = zero, b3 = zero, lo, hi;
    for (int i = 0; i < n; i++) {
        LOADV(lo, v + (size_t)i * vstride);
        LOADV(hi, v + (size_t)i * vstride + 8);
        a0 = a0 + s0[i] * lo;
        b0 = b0 + s0[i] * hi;
        a1 = a1 + s1[i] * lo;
        b1 = b1 + s1[i] * hi;
        a2 = a2 + s2[i] * lo;
        b2 = b2 + s2[i] * hi;
        a3 = a3 + s3[i] * lo;
        b3 = b3 + s3[i] * hi;
    }
    STOREV(o, a0);
    STOREV(o + 8, b0);
    STOREV(o + 16, a1);
    STOREV(o + 24, b1);
    STOREV(o + 32, a2);
    STOREV(o + 40, b2);
    STOREV(o + 48, a3);
    STOREV(o + 56, b3);
}

/* sums4 of one scalar stream (the columns or coefficients left over) */
INLINE void sums1(const float *s0, const float *v, size_t vstride, int n, float *o)
{
    const v8f zero = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    v8f a0 = zero, b0 = zero, lo, hi;
    for (int i = 0; i < n; i++) {
        LOADV(lo, v + (size_t)i * vstride);
        LOADV(hi, v + (size_t)i * vstride + 8);
        a0 = a0 + s0[i] * lo;
        b0 = b0 + s0[i] * hi;
    }
    STOREV(o, a0);
    STOREV(o + 8, b0);
}

/* Every frame with the coefficients padded to 16 lanes, m <= 16: stage 1 four segments at a time (scalars the
 * pixels, vectors tt's rows) and stage 2 four coefficients at a time (scalars T's rows, vectors Z's rows); each
 * sum in the header's order. (m <= 8 uses it too: the high vectors are zeros and cost their share.) */
CLONES static void frames_16(int k, int h, int wi, const float *arr, int win, int m, int stride, int n_rows, int n_cols,
                             const float *t, const float *tt, const float *ub, const float *wb, float *z, float *y,
                             float *out)
{
    enum { VW = 16 };
    const int used = (n_rows - 1) * stride + win;
    const size_t zr = (size_t)n_cols * VW;
    const v8f zero = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    for (int f = 0; f < k; f++) {
        const float *p = arr + (size_t)f * (size_t)h * (size_t)wi;
        for (int yy = 0; yy < used; yy++) {  /* stage 1: every row's segments at the patch columns */
            const float *row = p + (size_t)yy * wi;
            float *zrow = z + (size_t)yy * zr;
            int j = 0;
            for (; j + 4 <= n_cols; j += 4) {
                const float *q0 = row + (size_t)j * stride;
                sums4(q0, q0 + stride, q0 + 2 * stride, q0 + 3 * stride, tt, VW, win, zrow + (size_t)j * VW);
            }
            for (; j < n_cols; j++) {
                sums1(row + (size_t)j * stride, tt, VW, win, zrow + (size_t)j * VW);
            }
        }
        for (int i = 0; i < n_rows; i++) {  /* stage 2 and the band energy, patch by patch */
            for (int j = 0; j < n_cols; j++) {
                const float *zp = z + (size_t)i * stride * zr + (size_t)j * VW;
                int a = 0;
                for (; a + 4 <= m; a += 4) {
                    const float *t0 = t + (size_t)a * win;
                    sums4(t0, t0 + win, t0 + 2 * win, t0 + 3 * win, zp, zr, win, y + (size_t)a * VW);
                }
                for (; a < m; a++) {
                    sums1(t + (size_t)a * win, zp, zr, win, y + (size_t)a * VW);
                }
                const float y00 = y[0];
                v8f el = zero, eh = zero, yl, yh, ul, uh, wl, wh, dl, dh;
                for (int c = 0; c < m; c++) {
                    LOADV(yl, y + (size_t)c * VW);
                    LOADV(yh, y + (size_t)c * VW + 8);
                    LOADV(ul, ub + (size_t)c * VW);
                    LOADV(uh, ub + (size_t)c * VW + 8);
                    LOADV(wl, wb + (size_t)c * VW);
                    LOADV(wh, wb + (size_t)c * VW + 8);
                    dl = yl - y00 * ul;
                    dh = yh - y00 * uh;
                    el = el + (dl * dl) * wl;
                    eh = eh + (dh * dh) * wh;
                }
                float lanes[VW];
                STOREV(lanes, el);
                STOREV(lanes + 8, eh);
                float e = 0.f;
                for (int b = 0; b < m; b++) {
                    e = e + lanes[b];
                }
                out[((size_t)f * n_rows + i) * n_cols + j] = e;
            }
        }
    }
}

/* The same for any m <= MAX_WIN, the coefficients padded to wp lanes, its sums through memory (slower). */
CLONES static void frames_any(int k, int h, int wi, const float *arr, int win, int m, int stride, int n_rows,
                              int n_cols, int wp, const float *t, const float *tt, const float *ub, const float *wb,
                              float *z, float *y, float *out)
{
    const int used = (n_rows - 1) * stride + win, nv = wp / 8;
    const size_t zr = (size_t)n_cols * wp;
    const v8f zero = {0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f, 0.f};
    for (int f = 0; f < k; f++) {
        const float *p = arr + (size_t)f * (size_t)h * (size_t)wi;
        for (int yy = 0; yy < used; yy++) {
            for (int j = 0; j < n_cols; j++) {
                const float *q0 = p + (size_t)yy * wi + (size_t)j * stride;
                float *zo = z + (size_t)yy * zr + (size_t)j * wp;
                for (int v = 0; v < nv; v++) {
                    v8f acc = zero, tv;
                    for (int n = 0; n < win; n++) {
                        LOADV(tv, tt + (size_t)n * wp + 8 * v);
                        acc = acc + q0[n] * tv;
                    }
                    STOREV(zo + 8 * v, acc);
                }
            }
        }
        for (int i = 0; i < n_rows; i++) {
            for (int j = 0; j < n_cols; j++) {
                const float *zp = z + (size_t)i * stride * zr + (size_t)j * wp;
                for (int a = 0; a < m; a++) {
                    const float *t0 = t + (size_t)a * win;
                    for (int v = 0; v < nv; v++) {
                        v8f acc = zero, zv;
                        for (int r = 0; r < win; r++) {
                            LOADV(zv, zp + (size_t)r * zr + 8 * v);
                            acc = acc + t0[r] * zv;
                        }
                        STOREV(y + (size_t)a * wp + 8 * v, acc);
                    }
                }
                const float y00 = y[0];
                float e = 0.f, lanes[MAX_WIN];
                for (int v = 0; v < nv; v++) {
                    v8f acc = zero, yv, uv, wv, d;
                    for (int c = 0; c < m; c++) {
                        LOADV(yv, y + (size_t)c * wp + 8 * v);
                        LOADV(uv, ub + (size_t)c * wp + 8 * v);
                        LOADV(wv, wb + (size_t)c * wp + 8 * v);
                        d = yv - y00 * uv;
                        acc = acc + (d * d) * wv;
                    }
                    STOREV(lanes + 8 * v, acc);
                }
                for (int b = 0; b < m; b++) {
                    e = e + lanes[b];
                }
                out[((size_t)f * n_rows + i) * n_cols + j] = e;
            }
        }
    }
}

int fft_grid(int k, int h, int wi, const float *arr, int win, int m, int stride, int n_rows, int n_cols, const float *t,
             const float *wt, const float *u, float *out)
{
    if (win < 1 || win > MAX_WIN || m < 1 || m > MAX_WIN || stride < 1 || n_rows < 1 || n_cols < 1 || k < 0
        || (long)(n_rows - 1) * stride + win > h || (long)(n_cols - 1) * stride + win > wi) {
        return -1;
    }
    const int wp = m <= 16 ? 16 : 8 * ((m + 7) / 8);
    const int used = (n_rows - 1) * stride + win;
    float *z = malloc(sizeof(float) * (size_t)used * (size_t)n_cols * (size_t)wp);
    float *tt = calloc((size_t)win * (size_t)wp, sizeof(float));  /* tt[n][b] = T[b][n], lanes past m zero */
    float *ub = calloc((size_t)m * (size_t)wp, sizeof(float));    /* ub[a][b] = U[b][a] */
    float *wb = calloc((size_t)m * (size_t)wp, sizeof(float));    /* wb[a][b] = WT[b][a] */
    float *y = malloc(sizeof(float) * (size_t)m * (size_t)wp);    /* one patch's Y[a][b] */
    int status = -1;
    if (z != NULL && tt != NULL && ub != NULL && wb != NULL && y != NULL) {
        for (int b = 0; b < m; b++) {
            for (int n = 0; n < win; n++) {
                tt[(size_t)n * wp + b] = t[(size_t)b * win + n];
            }
            for (int a = 0; a < m; a++) {
                ub[(size_t)a * wp + b] = u[(size_t)b * m + a];
                wb[(size_t)a * wp + b] = wt[(size_t)b * m + a];
            }
        }
        if (wp == 16) {
            frames_16(k, h, wi, arr, win, m, stride, n_rows, n_cols, t, tt, ub, wb, z, y, out);
        } else {
            frames_any(k, h, wi, arr, win, m, stride, n_rows, n_cols, wp, t, tt, ub, wb, z, y, out);
        }
        status = 0;
    }
    free(z);
    free(tt);
    free(ub);
    free(wb);
    free(y);
    return status;
}
