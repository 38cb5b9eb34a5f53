/* Stage 6, only when node bounds are asked for (SPEC section 7). Leaves
 * take the minimum and maximum of their rays' points; internal nodes, one
 * level at a time from the bottom, fold their children's boxes; last, u and
 * v are widened by one binary32 step and clamped to [-1, 1]. Boxes are
 * [node][lo, hi][dim]; an empty root stays all zeros. */
/* The box of one leaf's rays perm[b .. e), from their point records. */
inline void leaf_box(global const float8 *restrict records,
                     global const uint *restrict perm, uint b, uint count,
                     global float *restrict out) {
  uint e = b + count;
  float8 lo = (float8)INFINITY, hi = (float8)-INFINITY;
  for (uint r = b; r < e; r++) {
    float8 x = records[perm[r]];
    lo = fmin(lo, x);
    hi = fmax(hi, x);
  }
  for (int k = 0; k < RT_DIMS; k++) {
    out[k] = e > b ? lo[k] : 0.0f;
    out[RT_DIMS + k] = e > b ? hi[k] : 0.0f;
  }
}

kernel void rt_leaf_bounds(global const float8 *restrict records,
                           global const uint *restrict perm,
                           global const uint *restrict node_first,
                           global const uint *restrict node_count,
                           global const uint *restrict leaf_ids, uint n_leaves,
                           uint chunk, global float *restrict box) {
  uint gid = get_global_id(0), l_end = chunk_end(gid, chunk, n_leaves);
  for (uint l = chunk_begin(gid, chunk, n_leaves); l < l_end; l++)
    leaf_box(records, perm, node_first[leaf_ids[l]], node_count[leaf_ids[l]],
             box + (size_t)leaf_ids[l] * RT_BOX_FLOATS);
}

/* One internal node's box from its children's boxes. */
inline void combine(global const uint *restrict child_first,
                    global const uchar *restrict child_count, uint node,
                    global float *restrict box) {
  if (child_count[node] == 0)
    return;
  float lo[RT_DIMS], hi[RT_DIMS];
  for (int k = 0; k < RT_DIMS; k++) {
    lo[k] = INFINITY;
    hi[k] = -INFINITY;
  }
  uint c0 = child_first[node], nc = child_count[node];
  for (uint c = c0; c < c0 + nc; c++) {
    global const float *cb = box + (size_t)c * RT_BOX_FLOATS;
    for (int k = 0; k < RT_DIMS; k++) {
      lo[k] = fmin(lo[k], cb[k]);
      hi[k] = fmax(hi[k], cb[RT_DIMS + k]);
    }
  }
  global float *out = box + (size_t)node * RT_BOX_FLOATS;
  for (int k = 0; k < RT_DIMS; k++) {
    out[k] = lo[k];
    out[RT_DIMS + k] = hi[k];
  }
}

kernel void rt_combine_bounds(global const uint *restrict child_first,
                              global const uchar *restrict child_count,
                              uint node_begin, uint node_end, uint chunk,
                              global float *restrict box) {
  uint gid = get_global_id(0), n = node_end - node_begin;
  uint end = chunk_end(gid, chunk, n);
  for (uint j = chunk_begin(gid, chunk, n); j < end; j++)
    combine(child_first, child_count, node_begin + j, box);
}

kernel void rt_widen_bounds(global const uint *restrict node_count,
                            uint n_nodes, uint chunk,
                            global float *restrict box) {
  uint gid = get_global_id(0), end = chunk_end(gid, chunk, n_nodes);
  for (uint node = chunk_begin(gid, chunk, n_nodes); node < end; node++) {
    if (node_count[node] == 0)
      continue;
    global float *b = box + (size_t)node * RT_BOX_FLOATS;
    for (int k = 3; k < RT_DIMS; k++) {
      b[k] = fmax(-1.0f, nextafter(b[k], -INFINITY));
      b[RT_DIMS + k] = fmin(1.0f, nextafter(b[RT_DIMS + k], INFINITY));
    }
  }
}
