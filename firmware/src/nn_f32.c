/* Float32 network: z = tanh(W z + b) per hidden layer, linear output, scalings folded by the generator. */
#include <stdint.h>
#include <string.h>

#include "finite.h"
#include "nn.h"
#include "nn_tanh_table.h"
#include "nn_weights.h"

/* tanh of a float by integer arithmetic: |x| is split into a piece index and a Q30 fraction straight
 * from its bits, a cubic in the fraction is evaluated in Q30 (64-bit products), and the result is
 * packed back into a float. Error about 3e-7; no soft-float library call, about 60 instructions. */
float nn_tanhf(float x)
{
    uint32_t bits;
    memcpy(&bits, &x, 4);
    const uint32_t sign = bits & 0x80000000u;
    const uint32_t mag = bits & 0x7FFFFFFFu;
    uint32_t out;
    if (mag > 0x7F800000u) { /* NaN: propagate it, so the caller sees a non-finite result */
        return x;
    } else if (mag >= 0x41000000u) { /* |x| >= 8 or infinite: saturate */
        out = TANH_AT_RANGE_BITS;
    } else if (mag < 0x38800000u) { /* |x| < 2^-14: tanh(x) = x to float precision */
        return x;
    } else {
        /* |x| * 2^TANH_PIECES_LOG2 as a fixed-point number with 30 fraction bits (fits 64 bits). */
        const int e = (int)(mag >> 23) - 127;                /* |x| = m * 2^(e - 23) */
        const uint64_t m = (uint64_t)((mag & 0x7FFFFFu) | 0x800000u);
        const int sh = e - 23 + TANH_PIECES_LOG2 + 30;       /* shift of m to Q30 */
        const uint64_t t = (sh >= 0) ? (m << sh) : (m >> -sh);
        const uint32_t i = (uint32_t)(t >> 30);
        const int64_t f = (int64_t)(t & 0x3FFFFFFFu);
        const int32_t *c = &tanh_pieces[4u * i];
        int64_t y = c[3];
        y = c[2] + ((y * f) >> 30);
        y = c[1] + ((y * f) >> 30);
        y = c[0] + ((y * f) >> 30);
        if (y <= 0) {
            return x;
        }
        /* Q30 value in (0, 1) -> float, round to nearest. */
        const uint32_t yq = (uint32_t)y;
        const int lz = __builtin_clz(yq);
        const uint32_t norm = yq << lz;                     /* leading one at bit 31 */
        out = ((uint32_t)(128 - lz) << 23) + ((norm >> 8) & 0x7FFFFFu) + ((norm >> 7) & 1u);
    }
    out |= sign;
    float r;
    memcpy(&r, &out, 4);
    return r;
}

int nn_forward_f32(const float *features, float *u_out)
{
    float buf_a[NN_MAX_WIDTH];
    float buf_b[NN_MAX_WIDTH];
    float *in = buf_a;
    float *out = buf_b;
    const float *w = nn_W;
    const float *b = nn_b;

    for (int i = 0; i < NN_N_IN; i++) {
        if (f32_bits_not_finite(features[i])) {
            return NN_ERR_NOT_FINITE;
        }
        in[i] = features[i];
    }
    for (int l = 0; l < NN_N_LAYERS; l++) {
        const int n_in = nn_dims[l];
        const int n_out = nn_dims[l + 1];
        const int last = (l == NN_N_LAYERS - 1);
        for (int o = 0; o < n_out; o++) {
            float s = b[o];
            for (int i = 0; i < n_in; i++) {
                s += w[i] * in[i];
            }
            w += n_in;
            out[o] = last ? s : nn_tanhf(s);
        }
        b += n_out;
        float *t = in;
        in = out;
        out = t;
    }
    float u = in[0];
    if (f32_bits_not_finite(u)) { /* an overflow inside the network (inf - inf) gave NaN */
        return NN_ERR_NOT_FINITE;
    }
    if (u > NN_U_MAX) {
        u = NN_U_MAX;
    } else if (u < -NN_U_MAX) {
        u = -NN_U_MAX;
    }
    *u_out = u;
    return NN_OK;
}
