/* Float32 network: z = tanh(W z + b) per hidden layer, linear output, scalings folded by the generator. */
#include "nn.h"
#include "nn_weights.h"

/* Rational minimax tanh (Eigen's generic_fast_tanh_float): a few ulp on [-7.9988, 7.9988], saturated
 * beyond. Costs 11 multiply-adds and one division, a third of newlib's tanhf in soft float. */
float nn_tanhf(float x)
{
    const float clamp = 7.99881172180175781f;
    if (x > clamp) {
        x = clamp;
    } else if (x < -clamp) {
        x = -clamp;
    }
    if (x < 0.0004f && x > -0.0004f) {
        return x;
    }
    const float x2 = x * x;
    float p = -2.76076847742355e-16f;
    p = p * x2 + 2.00018790482477e-13f;
    p = p * x2 + -8.60467152213735e-11f;
    p = p * x2 + 5.12229709037114e-08f;
    p = p * x2 + 1.48572235717979e-05f;
    p = p * x2 + 6.37261928875436e-04f;
    p = p * x2 + 4.89352455891786e-03f;
    p = p * x;
    float q = 1.19825839466702e-06f;
    q = q * x2 + 1.18534705686654e-04f;
    q = q * x2 + 2.26843463243900e-03f;
    q = q * x2 + 4.89352518554385e-03f;
    return p / q;
}

float nn_forward_f32(const float *features)
{
    float buf_a[NN_MAX_WIDTH];
    float buf_b[NN_MAX_WIDTH];
    float *in = buf_a;
    float *out = buf_b;
    const float *w = nn_W;
    const float *b = nn_b;

    for (int i = 0; i < NN_N_IN; i++) {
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
    if (u > NN_U_MAX) {
        u = NN_U_MAX;
    } else if (u < -NN_U_MAX) {
        u = -NN_U_MAX;
    }
    return u;
}
