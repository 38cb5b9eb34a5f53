/* raytree-reference: runs the reference builder on rays from a file and
 * writes the tree to stdout as a BuildResponse frame (docs/PROTOCOL.md), or
 * an Error frame, so tests in any language can compare a daemon's answer
 * with the reference byte for byte, with the same decoder.
 *
 * usage: raytree-reference RAYS [--leaf-size N] [--max-depth D]
 *          [--uv-bounds tight|full] [--invalid reject|separate]
 *          [--want nodes,leaves,node_bounds] [--leaf-order key|index]
 * RAYS holds n x 3 float32 origins, then n x 3 float32 directions. */
#include <stdio.h>
#include <stdlib.h>

#include "client/tools/flags.h"
#include "proto/codec.h"
#include "server/engine/engine.h"

static int write_frame(const rt_encoded_t *e) {
  if (fwrite(e->head, 1, e->head_len, stdout) != e->head_len)
    return 1;
  for (int i = 0; i < e->n_parts; i++)
    if (fwrite(e->part[i].base, 1, e->part[i].len, stdout) != e->part[i].len)
      return 1;
  return fflush(stdout) != 0;
}

/* The flags into opt and the rays' file into *path: RT_FLAGS_RUN, or the
 * exit status. Options take any 32-bit value: one out of range is
 * answered with an Error frame, as the daemon answers it. */
static int parse_flags(rt_options_t *opt, const char **path, int argc,
                       char **argv) {
  static const char *const uv[] = {"tight", "full", NULL};
  static const char *const invalid[] = {"reject", "separate", NULL};
  static const char *const orders[] = {"key", "index", NULL};
  /* Bit i is want[i]. */
  _Static_assert(RT_WANT_NODES == 1 && RT_WANT_LEAVES == 2 &&
                     RT_WANT_NODE_BOUNDS == 4,
                 "--want's names are the RT_WANT_* bits in order");
  static const char *const want[] = {"nodes", "leaves", "node_bounds", NULL};
  const rt_flag_t flags[] = {
      RT_FLAG_UINT("--leaf-size", opt->leaf_size, 0, UINT32_MAX, "N",
                   "split leaves with more rays"),
      RT_FLAG_UINT("--max-depth", opt->max_depth, 0, UINT32_MAX, "D",
                   "the deepest level"),
      RT_FLAG_CHOICE("--uv-bounds", opt->uv_bounds, uv, "tight|full",
                     "u, v bounds of the batch's own range or the full one"),
      RT_FLAG_CHOICE("--invalid", opt->invalid, invalid, "reject|separate",
                     "refuse a batch with invalid rays, or list them apart"),
      RT_FLAG_SET("--want", opt->want, want, "LIST",
                  "the arrays to answer: nodes, leaves, node_bounds or none"),
      RT_FLAG_CHOICE("--leaf-order", opt->leaf_order, orders, "key|index",
                     "rays inside a leaf by key or by index"),
  };
  const rt_flags_spec_t spec = {
      "raytree-reference",
      "Builds the tree of RAYS (n x 3 float32 origins, then n x 3 float32 "
      "directions)\nwith the reference builder and writes it to stdout as a "
      "BuildResponse frame,\nor an Error frame.",
      NULL,
      "RAYS",
      path,
      flags,
      sizeof(flags) / sizeof(*flags)};
  return rt_flags_parse(&spec, argc, argv);
}

/* The rays of the file at path into *rays (origins, then directions);
 * their number, or -1 after saying why. */
static long read_rays(const char *path, float **rays) {
  FILE *f = fopen(path, "rb");
  if (f == NULL) {
    perror(path);
    return -1;
  }
  fseek(f, 0, SEEK_END);
  long size = ftell(f);
  fseek(f, 0, SEEK_SET);
  *rays = size >= 0 ? malloc((size_t)size + 24) : NULL;
  if (*rays == NULL || fread(*rays, 1, (size_t)size, f) != (size_t)size) {
    fprintf(stderr, "raytree-reference: cannot read %s\n", path);
    fclose(f);
    return -1;
  }
  fclose(f);
  return size / 24;
}

int main(int argc, char **argv) {
  rt_options_t opt;
  rt_options_default(&opt);
  const char *path = NULL;
  int rc = parse_flags(&opt, &path, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  float *rays;
  long n = read_rays(path, &rays);
  if (n < 0)
    return 2;
  rt_batch_t b = {rays, rays + 3 * n, (size_t)n};
  rt_tree_t t;
  rt_error_t err;
  rt_encoded_t enc;
  rt_code_t code = rt_reference_build(&b, &opt, &t, &err);
  int built = code == RT_EOK;
  if (!built)
    code = rt_proto_encode_error(code, err.msg, 0, &enc);
  else
    code = rt_proto_encode_tree(&t, 0, 0.0, &enc, &err);
  rc = code != RT_EOK || write_frame(&enc);
  if (code == RT_EOK)
    rt_encoded_free(&enc);
  if (built)
    rt_tree_free(&t);
  free(rays);
  return rc;
}
