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
#include <string.h>

#include "codec.h"
#include "engine.h"

static int write_frame(const rt_encoded_t *e) {
  if (fwrite(e->head, 1, e->head_len, stdout) != e->head_len)
    return 1;
  for (int i = 0; i < e->n_parts; i++)
    if (fwrite(e->part[i].base, 1, e->part[i].len, stdout) != e->part[i].len)
      return 1;
  return fflush(stdout) != 0;
}

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: raytree-reference RAYS [options]\n");
    return 2;
  }
  rt_options_t opt;
  rt_options_default(&opt);
  for (int i = 2; i + 1 < argc; i += 2) {
    const char *a = argv[i], *v = argv[i + 1];
    if (!strcmp(a, "--leaf-size"))
      opt.leaf_size = (uint32_t)strtoul(v, NULL, 10);
    else if (!strcmp(a, "--max-depth"))
      opt.max_depth = (uint32_t)strtoul(v, NULL, 10);
    else if (!strcmp(a, "--uv-bounds"))
      opt.uv_bounds = strcmp(v, "full") ? RT_UV_TIGHT : RT_UV_FULL;
    else if (!strcmp(a, "--invalid"))
      opt.invalid =
          strcmp(v, "separate") ? RT_INVALID_REJECT : RT_INVALID_SEPARATE;
    else if (!strcmp(a, "--leaf-order")) {
      if (strcmp(v, "key") && strcmp(v, "index")) {
        fprintf(stderr,
                "raytree-reference: --leaf-order must be key or "
                "index, got %s\n",
                v);
        return 2;
      }
      opt.leaf_order =
          strcmp(v, "key") ? RT_LEAF_ORDER_INDEX : RT_LEAF_ORDER_KEY;
    } else if (!strcmp(a, "--want")) {
      char list[256];
      snprintf(list, sizeof(list), "%s", v);
      opt.want = 0;
      for (char *tok = strtok(list, ","); tok; tok = strtok(NULL, ","))
        opt.want |= !strcmp(tok, "nodes")         ? RT_WANT_NODES
                    : !strcmp(tok, "leaves")      ? RT_WANT_LEAVES
                    : !strcmp(tok, "node_bounds") ? RT_WANT_NODE_BOUNDS
                                                  : 0;
    } else {
      fprintf(stderr, "raytree-reference: unknown option %s\n", a);
      return 2;
    }
  }
  FILE *f = fopen(argv[1], "rb");
  if (f == NULL) {
    perror(argv[1]);
    return 2;
  }
  fseek(f, 0, SEEK_END);
  long size = ftell(f);
  fseek(f, 0, SEEK_SET);
  size_t n = (size_t)size / 24;
  float *rays = malloc((size_t)size + 24);
  if (rays == NULL || fread(rays, 1, (size_t)size, f) != (size_t)size)
    return 2;
  fclose(f);
  rt_batch_t b = {rays, rays + 3 * n, n};
  rt_tree_t t;
  rt_error_t err;
  rt_encoded_t enc;
  rt_code_t rc = rt_reference_build(&b, &opt, &t, &err);
  if (rc != RT_EOK)
    rc = rt_proto_encode_error(rc, err.msg, 0, &enc);
  else
    rc = rt_proto_encode_tree(&t, 0, 0.0, &enc, &err);
  if (rc != RT_EOK || write_frame(&enc))
    return 1;
  return 0;
}
