/* The camera's per-frame noise draws for `count` successive frames in one call: the C form of
 * microservo.cosim.microscope.frame_draws.frame_draw (whose docstring derives each step from numpy's
 * sources), which is what `numpy.random.default_rng([seed, frame])` gives for
 * `rng.integers(0, margin + 1, size=2)` and `rng.random() < 0.5`:
 *
 *   SeedSequence   the entropy's 32-bit words (the seed's, least significant first, then the frame's)
 *                  hashed into a pool of four and mixed (hashmix / mix), then 8 output words read as
 *                  PCG64's 128-bit seed and increment (all arithmetic modulo 2^32);
 *   PCG64          state and increment set (two steps), then XSL-RR 64-bit outputs (modulo 2^128);
 *   integers       Lemire's bounded method on the outputs' 32-bit halves (the low half first, the high
 *                  one kept for the next draw), with its rejection rule; margin 0 draws nothing;
 *   random < 0.5   the next 64-bit output's top bit is 0.
 *
 * The tests hold it equal to numpy's generator; microservo.native.frame_draws is its wrapper.
 * out[3 k + 0..2] = (row offset, column offset, negative) of frame frame0 + k.  Returns 0, or -1 when
 * there are more than MAX_SEED_WORDS seed words (the caller draws those frames the Python way).
 */
#include <stdint.h>

#define MAX_SEED_WORDS 16

#define INIT_A 0x43B0D7E5u
#define MULT_A 0x931E8875u
#define INIT_B 0x8B51F9DDu
#define MULT_B 0x58F38DEDu
#define MIX_MULT_L 0xCA01F9DDu
#define MIX_MULT_R 0x4973F715u
#define POOL 4

typedef unsigned __int128 u128;

static uint32_t hashmix(uint32_t value, uint32_t *h)
{
    value ^= *h;
    *h *= MULT_A;
    value *= *h;
    return value ^ (value >> 16);
}

static uint32_t mix(uint32_t x, uint32_t y)
{
    uint32_t r = MIX_MULT_L * x - MIX_MULT_R * y;
    return r ^ (r >> 16);
}

/* SeedSequence(words).generate_state(4, uint64) as PCG64 reads it */
static void seed_state(const uint32_t *words, int n, u128 *init, u128 *initseq)
{
    uint32_t h = INIT_A, pool[POOL], out[8];
    for (int i = 0; i < POOL; i++) pool[i] = hashmix(i < n ? words[i] : 0u, &h);
    for (int s = 0; s < POOL; s++)
        for (int d = 0; d < POOL; d++)
            if (s != d) pool[d] = mix(pool[d], hashmix(pool[s], &h));
    for (int s = POOL; s < n; s++)
        for (int d = 0; d < POOL; d++) pool[d] = mix(pool[d], hashmix(words[s], &h));
    uint32_t hb = INIT_B;
    for (int i = 0; i < 8; i++) {
        uint32_t v = pool[i % POOL] ^ hb;
        hb *= MULT_B;
        v *= hb;
        out[i] = v ^ (v >> 16);
    }
    *init = ((u128)((uint64_t)out[0] | ((uint64_t)out[1] << 32)) << 64) | ((uint64_t)out[2] | ((uint64_t)out[3] << 32));
    *initseq = ((u128)((uint64_t)out[4] | ((uint64_t)out[5] << 32)) << 64) | ((uint64_t)out[6] | ((uint64_t)out[7] << 32));
}

typedef struct {
    u128 state, inc, mult;
    uint32_t half; /* the kept high half of the last 64-bit output drawn as two 32-bit ones */
    int has_half;
} Pcg;

static uint64_t next64(Pcg *g)
{
    g->state = g->state * g->mult + g->inc;
    const unsigned rot = (unsigned)(g->state >> 122);
    const uint64_t x = (uint64_t)(g->state >> 64) ^ (uint64_t)g->state;
    return rot ? (x >> rot) | (x << (64u - rot)) : x;
}

static uint32_t next32(Pcg *g)
{
    if (g->has_half) {
        g->has_half = 0;
        return g->half;
    }
    const uint64_t r = next64(g);
    g->half = (uint32_t)(r >> 32);
    g->has_half = 1;
    return (uint32_t)r;
}

static uint32_t bounded(Pcg *g, uint32_t rng_excl, uint32_t threshold)
{
    uint64_t m = (uint64_t)next32(g) * rng_excl;
    if ((uint32_t)m < rng_excl)
        while ((uint32_t)m < threshold) m = (uint64_t)next32(g) * rng_excl;
    return (uint32_t)(m >> 32);
}

int frame_draws(const uint32_t *seed_words, int n_seed, uint64_t frame0, int count, uint32_t margin,
                int64_t *out)
{
    if (n_seed < 1 || n_seed > MAX_SEED_WORDS) return -1;
    uint32_t words[MAX_SEED_WORDS + 2];
    for (int i = 0; i < n_seed; i++) words[i] = seed_words[i];
    /* PCG64's multiplier 0x2360ED051FC65DA44385DF649FCCF645 */
    const u128 mult = ((u128)0x2360ED051FC65DA4ull << 64) | 0x4385DF649FCCF645ull;
    for (int k = 0; k < count; k++) {
        const uint64_t j = frame0 + (uint64_t)k;
        int n = n_seed;
        words[n++] = (uint32_t)j; /* 0 is the one word 0 */
        if (j >> 32) words[n++] = (uint32_t)(j >> 32);
        u128 init, initseq;
        seed_state(words, n, &init, &initseq);
        Pcg g = { 0, (initseq << 1) | 1u, mult, 0, 0 };
        g.state = g.inc; /* srandom: state 0, one step, add the seed, one step */
        g.state += init;
        g.state = g.state * mult + g.inc;
        int64_t *o = out + 3 * k;
        if (margin == 0) { /* numpy returns the lower bound without drawing */
            o[0] = o[1] = 0;
        } else {
            const uint32_t rng_excl = margin + 1u, threshold = (0xFFFFFFFFu - margin) % rng_excl;
            o[0] = bounded(&g, rng_excl, threshold);
            o[1] = bounded(&g, rng_excl, threshold);
        }
        o[2] = next64(&g) < ((uint64_t)1 << 63);
    }
    return 0;
}
