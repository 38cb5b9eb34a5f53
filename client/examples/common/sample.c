/* The generator and directions of sample.h. */
#include "client/examples/common/sample.h"

#include <math.h>

float demo_rnd(demo_rng_t *r) {
  r->state ^= r->state << 13;
  r->state ^= r->state >> 7;
  r->state ^= r->state << 17;
  return (float)(r->state >> 40) / 16777216.0f;
}

void demo_cosine_dir(const float n[3], float u1, float u2, float d[3]) {
  /* A basis about n from whichever axis is not nearly n. */
  float t[3] = {fabsf(n[0]) > 0.9f ? 0.0f : 1.0f,
                fabsf(n[0]) > 0.9f ? 1.0f : 0.0f, 0};
  float b1[3] = {n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2],
                 n[0] * t[1] - n[1] * t[0]};
  float bl = sqrtf(b1[0] * b1[0] + b1[1] * b1[1] + b1[2] * b1[2]);
  for (int k = 0; k < 3; k++)
    b1[k] /= bl;
  float b2[3] = {n[1] * b1[2] - n[2] * b1[1], n[2] * b1[0] - n[0] * b1[2],
                 n[0] * b1[1] - n[1] * b1[0]};
  float r = sqrtf(u1), phi = 6.2831853f * u2;
  float a = r * cosf(phi), b = r * sinf(phi), c = sqrtf(1 - u1);
  for (int k = 0; k < 3; k++)
    d[k] = a * b1[k] + b * b2[k] + c * n[k];
}
