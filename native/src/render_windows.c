/* The camera's windows of a flat scene at a pure translation, rendered and noised in one call:
 * microservo.cosim.microscope.camera.Camera.render_windows (its cv2.remap path with a translation's
 * coordinates) and Camera._add_noise, pixel by pixel, for N windows of one size stacked.
 *
 * Every operation is the one the Python path makes (the tests hold the two equal where OpenCV runs its
 * AVX2 code; microservo.native.render_windows is its wrapper):
 *
 *   coords  column x = (float)(s (x0 + i) + tx), row y = (float)(s (y0 + j) + ty) (doubles on the
 *           1/32-sample grid: exact), ix = floor(x), a = x - ix (likewise y, b);
 *   sample  cv2.remap INTER_LINEAR of a float32 level: t0 = fma(a, p01 - p00, p00),
 *           t1 = fma(a, p11 - p10, p10), v = fma(b, t1 - t0, t0) in float;
 *   noise   mode 2 (shot and read): t = sqrt(v * inv_gain + read_var) * n; mode 1 (read only):
 *           t = n * read_sigma; mode 0: t = 0; n the bank's normal at (oy + row, ox + column);
 *           v + t (v - t when negative) in float, rounded half to even and saturated to
 *           [0, maxval] (cv2.add / cv2.subtract with an 8- or 16-bit dtype, then the bit depth's clip).
 *
 * Returns 0, or -1 when a sample's neighbours leave the level (the border path: the caller renders
 * those windows the Python way).
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#if defined(__SSE__) && !defined(MICROSERVO_NO_SIMD)
#include <immintrin.h>
#endif

/* x + 1.5 * 2^23 - 1.5 * 2^23 rounds a float of magnitude under 2^22 to an integer, half to even (the
 * default rounding mode, as cvRound's); above ROUND_LIMIT every value saturates anyway. */
#define ROUND_MAGIC 12582912.0f
#define ROUND_LIMIT 4194304.0f
#define MAX_W 4096

#if defined(__GNUC__) && !defined(__clang__)
/* the row loops vectorized (O3): IEEE arithmetic either way, the same bits. (A "no-math-errno" here changed
 * nothing: sqrtf kept its errno branch and stayed scalar; shot_noise below takes SSE's square root.) */
#pragma GCC optimize("O3")
#endif

/* The bilinear sample of a row whose columns are STRIDE samples apart with one weight fa (a translation):
 * the general loop's operations, the stride a constant so that the loop vectorizes; the AVX2 + FMA build is
 * taken where the CPU has both (the same fmaf, so the same bits). */
#define SAMPLE_AFFINE(NAME, STRIDE, ATTR)                                                                      \
    ATTR static void NAME(const float *restrict r0, const float *restrict r1, float fa, float b,               \
                          float *restrict row, int w)                                                         \
    {                                                                                                         \
        for (int i = 0; i < w; i++) {                                                                         \
            float p00 = r0[STRIDE * i], p01 = r0[STRIDE * i + 1];                                             \
            float p10 = r1[STRIDE * i], p11 = r1[STRIDE * i + 1];                                             \
            float t0 = fmaf(fa, p01 - p00, p00);                                                              \
            float t1 = fmaf(fa, p11 - p10, p10);                                                              \
            row[i] = fmaf(b, t1 - t0, t0);                                                                    \
        }                                                                                                     \
    }

SAMPLE_AFFINE(sample_stride1, 1, )
SAMPLE_AFFINE(sample_stride2, 2, )
#if defined(__GNUC__) && defined(__x86_64__) && !defined(MICROSERVO_NO_SIMD)
#define HAVE_AVX2_SAMPLERS 1
SAMPLE_AFFINE(sample_stride1_avx2, 1, __attribute__((target("avx2,fma"))))
SAMPLE_AFFINE(sample_stride2_avx2_loop, 2, __attribute__((target("avx2,fma"))))

/* Stride 2 eight at a time: a row's samples 2i and 2i + 1 are the even and odd elements of sixteen
 * consecutive ones, split by two in-lane shuffles and a cross-lane permute (the compiler's gathers of the
 * loop above took eight permutes); then the same three fmaf of each pixel, the rest by the loop. */
__attribute__((target("avx2,fma"))) static void sample_stride2_avx2(const float *restrict r0, const float *restrict r1,
                                                                     float fa, float b, float *restrict row, int w)
{
    const __m256 va = _mm256_set1_ps(fa), vb = _mm256_set1_ps(b);
    int i = 0;
    for (; i + 8 <= w; i += 8) {
        const __m256 a0 = _mm256_loadu_ps(r0 + 2 * i), a1 = _mm256_loadu_ps(r0 + 2 * i + 8);
        const __m256 c0 = _mm256_loadu_ps(r1 + 2 * i), c1 = _mm256_loadu_ps(r1 + 2 * i + 8);
        const __m256 p00 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(_mm256_shuffle_ps(a0, a1, 0x88)), 0xD8));
        const __m256 p01 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(_mm256_shuffle_ps(a0, a1, 0xDD)), 0xD8));
        const __m256 p10 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(_mm256_shuffle_ps(c0, c1, 0x88)), 0xD8));
        const __m256 p11 = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(_mm256_shuffle_ps(c0, c1, 0xDD)), 0xD8));
        const __m256 t0 = _mm256_fmadd_ps(va, _mm256_sub_ps(p01, p00), p00);
        const __m256 t1 = _mm256_fmadd_ps(va, _mm256_sub_ps(p11, p10), p10);
        _mm256_storeu_ps(row + i, _mm256_fmadd_ps(vb, _mm256_sub_ps(t1, t0), t0));
    }
    if (i < w) {
        sample_stride2_avx2_loop(r0 + 2 * i, r1 + 2 * i, fa, b, row + i, w - i);
    }
}
#endif

typedef void (*sample_fn)(const float *restrict, const float *restrict, float, float, float *restrict, int);
typedef void (*store_fn)(const float *restrict, int, float, void *restrict);

static int have_avx2(void)
{
#ifdef HAVE_AVX2_SAMPLERS
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return 0;
#endif
}

/* the sampler of a translation's rows of stride s (1 or 2) for this CPU */
static sample_fn affine_sampler(int s)
{
#ifdef HAVE_AVX2_SAMPLERS
    if (have_avx2()) {
        return s == 1 ? sample_stride1_avx2 : sample_stride2_avx2;
    }
#endif
    return s == 1 ? sample_stride1 : sample_stride2;
}

/* the shot and read noise of a row: t = sqrt(v * inv_gain + read_var) * n, v - t (negative) or v + t, each
 * operation rounded in float; four at a time with SSE's square root where the compiler has it (the same IEEE
 * operations, no FMA: ISO C mode contracts nothing; sqrtf would vectorize only with -fno-math-errno) */
static inline void shot_noise(float *restrict row, const float *restrict nrow, int w, float inv_gain, float read_var,
                              int negative)
{
    int i = 0;
#if defined(__SSE__) && !defined(MICROSERVO_NO_SIMD)
    const __m128 g = _mm_set1_ps(inv_gain), v = _mm_set1_ps(read_var);
    for (; i + 4 <= w; i += 4) {
        __m128 r = _mm_loadu_ps(row + i);
        __m128 t = _mm_add_ps(_mm_mul_ps(r, g), v);
        t = _mm_mul_ps(_mm_sqrt_ps(t), _mm_loadu_ps(nrow + i));
        _mm_storeu_ps(row + i, negative ? _mm_sub_ps(r, t) : _mm_add_ps(r, t));
    }
#endif
    for (; i < w; i++) {
        float t = row[i] * inv_gain;
        t = t + read_var;
        t = sqrtf(t) * nrow[i];
        row[i] = negative ? row[i] - t : row[i] + t;
    }
}

#ifdef HAVE_AVX2_SAMPLERS
/* shot_noise eight at a time with AVX's square root (the same IEEE operations), the rest four at a time */
__attribute__((target("avx2,fma"))) static void shot_noise_avx2(float *restrict row, const float *restrict nrow, int w,
                                                                 float inv_gain, float read_var, int negative)
{
    const __m256 g = _mm256_set1_ps(inv_gain), v = _mm256_set1_ps(read_var);
    int i = 0;
    for (; i + 8 <= w; i += 8) {
        const __m256 r = _mm256_loadu_ps(row + i);
        __m256 t = _mm256_add_ps(_mm256_mul_ps(r, g), v);
        t = _mm256_mul_ps(_mm256_sqrt_ps(t), _mm256_loadu_ps(nrow + i));
        _mm256_storeu_ps(row + i, negative ? _mm256_sub_ps(r, t) : _mm256_add_ps(r, t));
    }
    shot_noise(row + i, nrow + i, w - i, inv_gain, read_var, negative);
}
#endif

/* The rounding (half to even) and saturation of OpenCV's float-to-integer arithmetic (cv2.add, cv2.subtract
 * with an integer dtype), branch-free: g <= 0 gives 0, 0 < g < ROUND_LIMIT the rounded value clipped to fmax,
 * g >= ROUND_LIMIT and NaN fmax (as OpenCV 5 saturates them) */
static inline float saturate(float g, float fmax)
{
    float r = (g + ROUND_MAGIC) - ROUND_MAGIC;
    r = r > fmax ? fmax : r;
    r = g > 0.f ? r : 0.f;
    return g < ROUND_LIMIT ? r : (g <= 0.f ? 0.f : fmax);
}

static void store_u8(const float *restrict row, int w, float fmax, void *restrict out)
{
    uint8_t *dst = out;
    for (int i = 0; i < w; i++) {
        dst[i] = (uint8_t)(int)saturate(row[i], fmax);
    }
}

static void store_u16(const float *restrict row, int w, float fmax, void *restrict out)
{
    uint16_t *dst = out;
    for (int i = 0; i < w; i++) {
        dst[i] = (uint16_t)(int)saturate(row[i], fmax);
    }
}

#ifdef HAVE_AVX2_SAMPLERS
/* saturate() of eight at a time: the same float additions and the same selections (ordered compares, false
 * for NaN as C's), then the cast of values already integers in [0, fmax] */
__attribute__((target("avx2,fma"))) static inline __m256i saturate8(__m256 g, __m256 fmax)
{
    const __m256 zero = _mm256_setzero_ps(), magic = _mm256_set1_ps(ROUND_MAGIC);
    __m256 r = _mm256_sub_ps(_mm256_add_ps(g, magic), magic);
    r = _mm256_blendv_ps(r, fmax, _mm256_cmp_ps(r, fmax, _CMP_GT_OQ));
    r = _mm256_blendv_ps(zero, r, _mm256_cmp_ps(g, zero, _CMP_GT_OQ));
    const __m256 big = _mm256_blendv_ps(fmax, zero, _mm256_cmp_ps(g, zero, _CMP_LE_OQ));
    r = _mm256_blendv_ps(big, r, _mm256_cmp_ps(g, _mm256_set1_ps(ROUND_LIMIT), _CMP_LT_OQ));
    return _mm256_cvttps_epi32(r);
}

/* saturate8 of sixteen: two vectors of eight 32-bit values packed to sixteen u16 (unsigned saturation, which
 * values in [0, fmax] never reach) and put back in order */
__attribute__((target("avx2,fma"))) static inline __m256i saturate16(const float *row, __m256 vmax)
{
    const __m256i a = saturate8(_mm256_loadu_ps(row), vmax), b = saturate8(_mm256_loadu_ps(row + 8), vmax);
    return _mm256_permute4x64_epi64(_mm256_packus_epi32(a, b), 0xD8);
}

__attribute__((target("avx2,fma"))) static void store_u8_avx2(const float *restrict row, int w, float fmax,
                                                               void *restrict out)
{
    uint8_t *dst = out;
    const __m256 vmax = _mm256_set1_ps(fmax);
    int i = 0;
    for (; i + 16 <= w; i += 16) {
        const __m256i ab = saturate16(row + i, vmax);
        _mm_storeu_si128((__m128i *)(dst + i),
                         _mm_packus_epi16(_mm256_castsi256_si128(ab), _mm256_extracti128_si256(ab, 1)));
    }
    store_u8(row + i, w - i, fmax, dst + i);
}

__attribute__((target("avx2,fma"))) static void store_u16_avx2(const float *restrict row, int w, float fmax,
                                                                void *restrict out)
{
    uint16_t *dst = out;
    const __m256 vmax = _mm256_set1_ps(fmax);
    int i = 0;
    for (; i + 16 <= w; i += 16) {
        _mm256_storeu_si256((__m256i *)(dst + i), saturate16(row + i, vmax));
    }
    store_u16(row + i, w - i, fmax, dst + i);
}
#endif

/* the row store (rounding and saturation) for this CPU and output type */
static store_fn row_store(int out16)
{
#ifdef HAVE_AVX2_SAMPLERS
    if (have_avx2()) {
        return out16 ? store_u16_avx2 : store_u8_avx2;
    }
#endif
    return out16 ? store_u16 : store_u8;
}

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__) && !defined(MICROSERVO_NO_SIMD)
/* the FMA instruction where the CPU has it (libm's exact fmaf otherwise): the same bits either way */
__attribute__((target_clones("fma", "default")))
#endif
static int render_windows(const float *level, int lw, int lh, int s, double tx, double ty, int n, const int64_t *wins,
                   int w, int h, const float *bank, int bank_w, int oy, int ox, int negative, int mode,
                   float inv_gain, float read_var, float read_sigma, int out16, int maxval, void *out)
{
    for (int k = 0; k < n; k++) {
        int64_t x0 = wins[4 * k], y0 = wins[4 * k + 1];
        float cx_first = (float)((double)s * (double)x0 + tx);
        float cx_last = (float)((double)s * (double)(x0 + w - 1) + tx);
        float cy_first = (float)((double)s * (double)y0 + ty);
        float cy_last = (float)((double)s * (double)(y0 + h - 1) + ty);
        if (!(floorf(cx_first) >= 0.f && floorf(cx_last) + 1.f <= (float)(lw - 1) && floorf(cy_first) >= 0.f
              && floorf(cy_last) + 1.f <= (float)(lh - 1))) {
            return -1;
        }
    }
    if (w > MAX_W) {
        return -1;
    }
    size_t col[MAX_W];
    float frac[MAX_W], row[MAX_W];
    const float fmax = (float)maxval;
    const store_fn store = row_store(out16);
    const int avx2 = have_avx2();
    for (int k = 0; k < n; k++) {
        int64_t x0 = wins[4 * k], y0 = wins[4 * k + 1];
        for (int i = 0; i < w; i++) {  /* the coordinates are >= 0 (checked above): floor is the cast */
            float cx = (float)((double)s * (double)(x0 + i) + tx);
            col[i] = (size_t)cx;
            frac[i] = cx - (float)col[i];
        }
        /* a translation's columns: one weight, one stride (s = 1 or 2 samples) along the whole row */
        int affine = s == 1 || s == 2;
        for (int i = 1; i < w && affine; i++) {
            if (frac[i] != frac[0] || col[i] != col[0] + (size_t)s * (size_t)i) {
                affine = 0;
            }
        }
        sample_fn sampler = affine ? affine_sampler(s) : NULL;
        for (int j = 0; j < h; j++) {
            float cy = (float)((double)s * (double)(y0 + j) + ty);
            size_t iy = (size_t)cy;
            float b = cy - (float)iy;
            const float *r0 = level + iy * (size_t)lw, *r1 = r0 + lw;
            const float *nrow = bank + (size_t)(oy + y0 + j) * (size_t)bank_w + (size_t)(ox + x0);
            size_t o = ((size_t)k * h + j) * (size_t)w;
            if (sampler != NULL) {
                sampler(r0 + col[0], r1 + col[0], frac[0], b, row, w);
            } else {
                for (int i = 0; i < w; i++) {
                    size_t c = col[i];
                    float fa = frac[i];
                    float p00 = r0[c], p01 = r0[c + 1], p10 = r1[c], p11 = r1[c + 1];
                    float t0 = fmaf(fa, p01 - p00, p00);
                    float t1 = fmaf(fa, p11 - p10, p10);
                    row[i] = fmaf(b, t1 - t0, t0);
                }
            }
            if (mode == 2) {
#ifdef HAVE_AVX2_SAMPLERS
                if (avx2) {
                    shot_noise_avx2(row, nrow, w, inv_gain, read_var, negative);
                } else
#endif
                shot_noise(row, nrow, w, inv_gain, read_var, negative);
            } else if (mode == 1) {
                if (negative) {
                    for (int i = 0; i < w; i++) {
                        row[i] = row[i] - nrow[i] * read_sigma;
                    }
                } else {
                    for (int i = 0; i < w; i++) {
                        row[i] = row[i] + nrow[i] * read_sigma;
                    }
                }
            } /* mode 0 adds 0, which turns only -0 into +0: both saturate to 0, so nothing is added */
            store(row, w, fmax, out16 ? (void *)((uint16_t *)out + o) : (void *)((uint8_t *)out + o));
        }
    }
    return 0;
}

/* render_windows with its arguments as one struct (named fields; microservo.native.render_windows mirrors it
 * as a ctypes.Structure): one ctypes argument per call instead of 22 */
struct render_args {
    const float *level;
    int64_t level_w, level_h, stride, n_windows, w, h;
    double tx, ty;
    const int64_t *windows;
    const float *bank;
    int64_t bank_w, bank_y, bank_x, negative, noise_mode, out16, maxval;
    double inv_gain, read_var, read_sigma;
    void *out;
};

int render_windows_args(const struct render_args *a)
{
    return render_windows(a->level, (int)a->level_w, (int)a->level_h, (int)a->stride, a->tx, a->ty, (int)a->n_windows,
                          a->windows, (int)a->w, (int)a->h, a->bank, (int)a->bank_w, (int)a->bank_y, (int)a->bank_x,
                          (int)a->negative, (int)a->noise_mode, (float)a->inv_gain, (float)a->read_var,
                          (float)a->read_sigma, (int)a->out16, (int)a->maxval, a->out);
}
