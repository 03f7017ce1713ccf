/* Fixed-point network: int32 inputs in Q(nnq_in_frac[i]) (at most Q20; the first layer's weights have one
 * exponent per column, the generator matching each feature's fraction bits to it), Q15 hidden activations,
 * int16 weights with per-layer exponents,
 * 64-bit accumulation (SMLAL), a Q15 tanh table with linear interpolation. Mirrors
 * towkite.embedded.codegen.mlp_forward_q bit for bit.
 *
 * The generator lists the layers in NNQ_LAYERS with their sizes, offsets and shifts as constants, so each
 * layer below is specialised at compile time: the dot products unroll and the 64-bit shifts are by
 * constants. A hidden neuron's bias is added after the shift, which is exact: (acc + b 2^d) >> d equals
 * (acc >> d) + b for an arithmetic shift. */
#include <stdint.h>
#include <string.h>

#include "nn.h"
#include "nn_weights_q.h"

#define TANH_SH (NNQ_PRE_FRAC - NNQ_TANH_PER_UNIT_LOG2)
#define TANH_LIM ((int32_t)NNQ_TANH_N << TANH_SH)

#define ALWAYS_INLINE static inline __attribute__((always_inline))

/* tanh of s in Q16 -> Q15; |s| is clamped to the table's range. */
ALWAYS_INLINE int32_t tanh_q15(int64_t s)
{
    uint32_t m;
    if (s >= (int64_t)TANH_LIM || s <= -(int64_t)TANH_LIM) {
        m = (uint32_t)TANH_LIM;
    } else {
        m = (s < 0) ? (uint32_t)(-(int32_t)s) : (uint32_t)s;
    }
    const uint32_t i = m >> TANH_SH;
    const int32_t f = (int32_t)(m & ((1u << TANH_SH) - 1u));
    const int32_t t = nnq_tanh[i] + (((nnq_tanh[i + 1] - nnq_tanh[i]) * f) >> TANH_SH);
    return (s < 0) ? -t : t;
}

/* *q = (int32_t)(x * 2^frac) truncated, saturated at +-(2^31 - 1), straight from the float's bits (no
 * soft-float calls); frac <= 20. Returns NN_ERR_NOT_FINITE (and leaves *q unchanged) for NaN or infinity. */
ALWAYS_INLINE int to_q(float x, const int frac, int32_t *q)
{
    uint32_t bits;
    memcpy(&bits, &x, 4);
    const uint32_t mag = bits & 0x7FFFFFFFu;
    int32_t v;
    const int e = (int)(mag >> 23) - 127; /* |x| = m * 2^(e - 23) */
    if (mag >= 0x7F800000u) { /* infinity or NaN */
        return NN_ERR_NOT_FINITE;
    } else if (e + frac >= 31) { /* |x| * 2^frac >= 2^31 */
        v = INT32_MAX;
    } else {
        const uint32_t m = (mag & 0x7FFFFFu) | 0x800000u;
        const int sh = e - 23 + frac;         /* |x| * 2^frac = m * 2^sh */
        if (sh >= 0) {
            v = (int32_t)(m << sh);
        } else if (sh > -24) {
            v = (int32_t)(m >> -sh);
        } else {
            v = 0;
        }
    }
    *q = (bits & 0x80000000u) ? -v : v;
    return NN_OK;
}

ALWAYS_INLINE int64_t dot(const int32_t *a, const int16_t *w, const int n)
{
    int64_t acc = 0;
#pragma GCC unroll 16
    for (int i = 0; i < n; i++) {
        acc += (int64_t)a[i] * w[i];
    }
    return acc;
}

ALWAYS_INLINE void hidden(const int32_t *in, int32_t *out, const int n_in, const int n_out, const int w_off,
                          const int b_off, const int down)
{
    const int16_t *w = nnq_W + w_off;
    for (int o = 0; o < n_out; o++) {
        const int64_t s = (dot(in, w, n_in) >> down) + nnq_b[b_off + o];
        out[o] = tanh_q15(s);
        w += n_in;
    }
}

ALWAYS_INLINE float output(const int32_t *in, const int n_in, const int w_off, const int b_off, const int down)
{
    const int64_t acc = dot(in, nnq_W + w_off, n_in) + ((int64_t)nnq_b[b_off] << down);
    return (float)acc * NNQ_OUT_SCALE;
}

int nn_forward_q15(const float *features, float *u_out)
{
    int32_t buf_a[NN_MAX_WIDTH];
    int32_t buf_b[NN_MAX_WIDTH];
    int32_t *in = buf_a;
    int32_t *out = buf_b;
    int32_t *t;
    float u = 0.0f;

    for (int i = 0; i < NN_N_IN; i++) {
        if (to_q(features[i], nnq_in_frac[i], &in[i]) != NN_OK) {
            return NN_ERR_NOT_FINITE;
        }
    }
#define NNQ_HIDDEN(n_in, n_out, w_off, b_off, down) \
    hidden(in, out, n_in, n_out, w_off, b_off, down); t = in; in = out; out = t;
#define NNQ_OUTPUT(n_in, w_off, b_off, down) u = output(in, n_in, w_off, b_off, down);
    NNQ_LAYERS
#undef NNQ_HIDDEN
#undef NNQ_OUTPUT
    (void)t;
    (void)out;
    if (u > NN_U_MAX) {
        u = NN_U_MAX;
    } else if (u < -NN_U_MAX) {
        u = -NN_U_MAX;
    }
    *u_out = u;
    return NN_OK;
}
