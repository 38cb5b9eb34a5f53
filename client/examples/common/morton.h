/* The Morton codes both Embree demos order rays by (raytree-ao,
 * raytree-pt): the origin-direction key of Meister et al. (I3D 2020),
 * the competing technique, and raytreed's leaves put in spatial order. */
#ifndef DEMO_MORTON_H
#define DEMO_MORTON_H

#include <stddef.h>
#include <stdint.h>

#include "raytree/client.h"

/* The Morton code of point p quantized to `bits` bits an axis (at most
 * 21) within [lo, hi]. */
uint64_t demo_origin_code(const float *p, const float lo[3], const float hi[3],
                          int bits);

/* Sorts (key[i], val[i]) by key, stably: LSD radix, skipping a digit
 * every key shares. The result may end in the scratch arrays key2, val2;
 * the returned pointer says where the values are. */
uint32_t *demo_radix_sort(uint64_t *key, uint32_t *val, uint64_t *key2,
                          uint32_t *val2, size_t n);

/* Sorts the rays base .. base + n - 1 (origins o, directions d, 3 floats
 * each) by a 64-bit key, the Morton code of the origin quantized to 10
 * bits an axis within [lo, hi] above the Morton code of the direction's
 * octahedral map at 16 bits a coordinate, into order[0 .. n) (ray
 * indices, base included). Ties keep index order. */
void demo_morton_order(const float *o, const float *d, size_t base, size_t n,
                       const float lo[3], const float hi[3], uint32_t *order);

/* The leaves of t, a tree over the rays base .. of origins o, ordered by
 * the Morton code of their first ray's origin (`bits` bits an axis within
 * [lo, hi]), ties by leaf, so that consecutive leaves are neighbours in
 * space as well: for each in that order start[] (base + its offset into
 * perm) and count[]. Returns the number of leaves. */
size_t demo_leaf_groups(const float *o, size_t base, const rt_tree_t *t,
                        const float lo[3], const float hi[3], int bits,
                        uint32_t *start, uint32_t *count);

#endif
