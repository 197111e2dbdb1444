/* The camera's windows of a flat scene at a pure translation, rendered and noised in one call:
 * microservo.cosim.microscope.camera.Camera.render_windows (its cv2.remap path with a translation's
 * coordinates) and Camera._add_noise, pixel by pixel, for N windows of one size stacked.
 *
 * Every operation is the one the Python path makes (microservo.cosim.microscope.render_native checks
 * that this machine's OpenCV gives the same bits before it is used):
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

/* x + 1.5 * 2^23 - 1.5 * 2^23 rounds a float of magnitude under 2^22 to an integer, half to even (the
 * default rounding mode, as cvRound's); above ROUND_LIMIT every value saturates anyway. */
#define ROUND_MAGIC 12582912.0f
#define ROUND_LIMIT 4194304.0f
#define MAX_W 4096

#if defined(__GNUC__) && defined(__x86_64__) && !defined(__clang__)
/* the FMA instruction where the CPU has it (libm's exact fmaf otherwise): the same bits either way */
__attribute__((target_clones("fma", "default")))
#endif
int render_windows(const float *level, int lw, int lh, int s, double tx, double ty, int n, const int64_t *wins,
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
    for (int k = 0; k < n; k++) {
        int64_t x0 = wins[4 * k], y0 = wins[4 * k + 1];
        for (int i = 0; i < w; i++) {  /* the coordinates are >= 0 (checked above): floor is the cast */
            float cx = (float)((double)s * (double)(x0 + i) + tx);
            col[i] = (size_t)cx;
            frac[i] = cx - (float)col[i];
        }
        for (int j = 0; j < h; j++) {
            float cy = (float)((double)s * (double)(y0 + j) + ty);
            size_t iy = (size_t)cy;
            float b = cy - (float)iy;
            const float *r0 = level + iy * (size_t)lw, *r1 = r0 + lw;
            const float *nrow = bank + (size_t)(oy + y0 + j) * (size_t)bank_w + (size_t)(ox + x0);
            size_t o = ((size_t)k * h + j) * (size_t)w;
            for (int i = 0; i < w; i++) {
                size_t c = col[i];
                float fa = frac[i];
                float p00 = r0[c], p01 = r0[c + 1], p10 = r1[c], p11 = r1[c + 1];
                float t0 = fmaf(fa, p01 - p00, p00);
                float t1 = fmaf(fa, p11 - p10, p10);
                row[i] = fmaf(b, t1 - t0, t0);
            }
            if (mode == 2) {
                for (int i = 0; i < w; i++) {
                    float t = row[i] * inv_gain;
                    t = t + read_var;
                    t = sqrtf(t);
                    t = t * nrow[i];
                    row[i] = negative ? row[i] - t : row[i] + t;
                }
            } else if (mode == 1) {
                for (int i = 0; i < w; i++) {
                    float t = nrow[i] * read_sigma;
                    row[i] = negative ? row[i] - t : row[i] + t;
                }
            } else {
                for (int i = 0; i < w; i++) {
                    row[i] = row[i] + 0.0f;
                }
            }
            for (int i = 0; i < w; i++) {
                float g = row[i];
                int q;
                if (g < ROUND_LIMIT) {  /* also NaN (cvRound's INT_MIN) and negatives: saturated to 0 */
                    q = g > 0.f ? (int)((g + ROUND_MAGIC) - ROUND_MAGIC) : 0;
                    q = q > maxval ? maxval : q;
                } else {
                    q = g < 2147483648.f ? maxval : 0;  /* beyond int's range cvRound gives INT_MIN */
                }
                if (out16) {
                    ((uint16_t *)out)[o + i] = (uint16_t)q;
                } else {
                    ((uint8_t *)out)[o + i] = (uint8_t)q;
                }
            }
        }
    }
    return 0;
}
