/* Cody-Waite reduction by pi/2 in three parts (exact products for |n| < 2^15) and the Cephes minimax
 * kernels on [-pi/4, pi/4]: about 1 ulp for |x| < 8000. */
#include "fastmath.h"

#undef sinf
#undef cosf
#undef tanf

static float reduce(float x, int *quadrant)
{
    const float k = x * 0.636619772367581343f;
    const int n = (int)(k >= 0.0f ? k + 0.5f : k - 0.5f);
    const float fn = (float)n;
    float r = x - fn * 1.5703125f;
    r = r - fn * 4.837512969970703125e-4f;
    r = r - fn * 7.54978995489188216e-8f;
    *quadrant = n & 3;
    return r;
}

static float kernel_sin(float r, float z)
{
    return ((-1.9515295891e-4f * z + 8.3321608736e-3f) * z - 1.6666654611e-1f) * z * r + r;
}

static float kernel_cos(float z)
{
    return ((2.443315711809948e-5f * z - 1.388731625493765e-3f) * z + 4.166664568298827e-2f) * z * z - 0.5f * z +
           1.0f;
}

/* sin of r + q·π/2 for the reduced argument r (z = r²): cos is the same with the quadrant advanced by one. */
static float quadrant_sin(float r, float z, int q)
{
    switch (q & 3) {
    case 0:
        return kernel_sin(r, z);
    case 1:
        return kernel_cos(z);
    case 2:
        return -kernel_sin(r, z);
    default:
        return -kernel_cos(z);
    }
}

float fm_sinf(float x)
{
    int q;
    const float r = reduce(x, &q);
    return quadrant_sin(r, r * r, q);
}

float fm_cosf(float x)
{
    int q;
    const float r = reduce(x, &q);
    return quadrant_sin(r, r * r, q + 1);
}

float fm_tanf(float x)
{
    int q;
    const float r = reduce(x, &q);
    const float z = r * r;
    const float s = kernel_sin(r, z);
    const float c = kernel_cos(z);
    return (q & 1) ? -c / s : s / c;
}
