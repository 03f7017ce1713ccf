/* Fixed-point network: Q20 inputs, Q15 hidden activations, int16 weights with per-layer exponents,
 * 64-bit accumulation (SMLAL), a Q15 tanh table with linear interpolation. Mirrors
 * towkite.codegen.mlp_forward_q. */
#include <stdint.h>
#include <string.h>

#include "nn.h"
#include "nn_weights_q.h"

#define TANH_SH (NNQ_PRE_FRAC - NNQ_TANH_PER_UNIT_LOG2)
#define TANH_LIM ((int32_t)NNQ_TANH_N << TANH_SH)

static int32_t tanh_q15(int32_t s)
{
    uint32_t m = (s < 0) ? (uint32_t)0 - (uint32_t)s : (uint32_t)s;
    if (m > (uint32_t)TANH_LIM) {
        m = (uint32_t)TANH_LIM;
    }
    const uint32_t i = m >> TANH_SH;
    const int32_t f = (int32_t)(m & ((1u << TANH_SH) - 1u));
    const int32_t t = nnq_tanh[i] + (((nnq_tanh[i + 1] - nnq_tanh[i]) * f) >> TANH_SH);
    return (s < 0) ? -t : t;
}

/* (int32_t)(x * 2^20) with |x| clamped to 2047, straight from the float's bits (no soft-float calls). */
static int32_t to_q20(float x)
{
    uint32_t bits;
    memcpy(&bits, &x, 4);
    const uint32_t mag = bits & 0x7FFFFFFFu;
    int32_t v;
    if (mag >= 0x44FFE000u) { /* |x| >= 2047, infinity or NaN */
        v = (int32_t)(2047u << 20);
    } else {
        const int e = (int)(mag >> 23) - 127; /* |x| = m * 2^(e - 23) */
        const uint32_t m = (mag & 0x7FFFFFu) | 0x800000u;
        const int sh = e - 3;                 /* |x| * 2^20 = m * 2^(e - 3) */
        if (sh >= 0) {
            v = (int32_t)(m << sh);
        } else if (sh > -24) {
            v = (int32_t)(m >> -sh);
        } else {
            v = 0;
        }
    }
    return (bits & 0x80000000u) ? -v : v;
}

float nn_forward_q15(const float *features)
{
    int32_t buf_a[NN_MAX_WIDTH];
    int32_t buf_b[NN_MAX_WIDTH];
    int32_t *in = buf_a;
    int32_t *out = buf_b;
    const int16_t *w = nnq_W;
    const int32_t *b = nnq_b;
    float u = 0.0f;

    for (int i = 0; i < NN_N_IN; i++) {
        in[i] = to_q20(features[i]);
    }
    for (int l = 0; l < NN_N_LAYERS; l++) {
        const int n_in = nn_dims[l];
        const int n_out = nn_dims[l + 1];
        const int down = nnq_shift[l] - NNQ_PRE_FRAC;
        const int64_t bias_scale = (int64_t)1 << down;
        for (int o = 0; o < n_out; o++) {
            int64_t acc = (int64_t)b[o] * bias_scale;
            for (int i = 0; i < n_in; i++) {
                acc += (int64_t)in[i] * w[i];
            }
            w += n_in;
            if (l == NN_N_LAYERS - 1) {
                u = (float)acc * NNQ_OUT_SCALE;
            } else {
                int64_t s = acc >> down;
                if (s > INT32_MAX) {
                    s = INT32_MAX;
                } else if (s < -INT32_MAX) {
                    s = -INT32_MAX;
                }
                out[o] = tanh_q15((int32_t)s);
            }
        }
        b += n_out;
        int32_t *t = in;
        in = out;
        out = t;
    }
    if (u > NN_U_MAX) {
        u = NN_U_MAX;
    } else if (u < -NN_U_MAX) {
        u = -NN_U_MAX;
    }
    return u;
}
