/* Random numbers and directions both Embree demos draw (raytree-ao,
 * raytree-pt): one generator and seed, so that the terrain's boxes stand
 * in the same places in both, and one cosine-weighted direction. */
#ifndef DEMO_SAMPLE_H
#define DEMO_SAMPLE_H

#include <stdint.h>

/* A xorshift64 generator; start it at DEMO_RNG_SEED. */
typedef struct {
  uint64_t state;
} demo_rng_t;

#define DEMO_RNG_SEED 88172645463325252ull

/* The next number of r, uniform in [0, 1) at 24 bits. */
float demo_rnd(demo_rng_t *r);

/* A cosine-weighted direction about the unit normal n from the uniform
 * numbers u1, u2, into d. */
void demo_cosine_dir(const float n[3], float u1, float u2, float d[3]);

#endif
