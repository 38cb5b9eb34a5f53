/* raytree-example: what a renderer does with raytreed, in one file to copy
 * (its flags aside: they come from the tools' flags module, flags.h).
 *
 * It makes a batch of ambient-occlusion rays (points on surfaces, cosine-
 * weighted directions about the normals), sends it to the daemon, and then
 * walks the leaves: each leaf is a group of coherent rays, perm[first ..
 * first + count) in ray indices, to trace together (with packets, or one
 * after the other for the cache's sake). Here "tracing" measures how
 * coherent each group is: the angle between its rays and their mean. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "client/tools/flags.h"
#include "raytree/client.h"

/* The example builds against the installed library and the tools' flags
 * module alone (tests/test_install.sh), so it keeps its own clock. */
static double wall_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* A small seeded generator, so runs repeat. */
static float rnd(uint64_t *s) {
  *s = *s * 6364136223846793005ull + 1442695040888963407ull;
  return (float)(*s >> 40) / 16777216.0f;
}

/* AO rays from points on the six faces of a box, about each face's
 * normal. */
static void make_rays(float *o, float *d, size_t n) {
  uint64_t s = 42;
  for (size_t i = 0; i < n; i++) {
    int face = (int)(rnd(&s) * 6) % 6, axis = face / 2;
    float sign = face & 1 ? 1.0f : -1.0f;
    for (int k = 0; k < 3; k++)
      o[3 * i + k] = 2 * rnd(&s) - 1;
    o[3 * i + axis] = sign;
    float r1 = rnd(&s), r2 = rnd(&s), r = sqrtf(r1), phi = 6.2831853f * r2;
    d[3 * i + axis] = sign * sqrtf(1 - r1);
    d[3 * i + (axis + 1) % 3] = r * cosf(phi);
    d[3 * i + (axis + 2) % 3] = r * sinf(phi);
  }
}

/* The "trace" of one coherent group: the widest angle (degrees) between a
 * ray and the group's mean direction. */
static double trace_group(const float *d, const uint32_t *rays, uint32_t n) {
  double m[3] = {0, 0, 0};
  for (uint32_t i = 0; i < n; i++)
    for (int k = 0; k < 3; k++)
      m[k] += d[3 * (size_t)rays[i] + k];
  double len = sqrt(m[0] * m[0] + m[1] * m[1] + m[2] * m[2]);
  double widest = 0;
  for (uint32_t i = 0; i < n; i++) {
    const float *v = d + 3 * (size_t)rays[i];
    double dot = (v[0] * m[0] + v[1] * m[1] + v[2] * m[2]) / len;
    double a = acos(dot > 1 ? 1 : dot < -1 ? -1 : dot) * 180 / M_PI;
    if (a > widest)
      widest = a;
  }
  return widest;
}

/* The flags: where the daemon is (--socket, --tcp, --timeout), how many
 * rays, the leaf size. RT_FLAGS_RUN, or the exit status. */
static int parse_flags(int argc, char **argv, rt_flags_conn_t *conn, size_t *n,
                       rt_options_t *opt) {
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(conn),
      RT_FLAG_TCP(conn),
      RT_FLAG_TIMEOUT(conn, "give up on the daemon after this long"),
      RT_FLAG_UINT("--rays", *n, 0, 1u << 24, "N", "AO rays to classify"),
      RT_FLAG_UINT("--leaf-size", opt->leaf_size, 1, RT_MAX_LEAF_SIZE, "N",
                   "split leaves with more rays"),
  };
  const rt_flags_spec_t spec = {
      "raytree-example",
      "Classifies a batch of ambient-occlusion rays and walks the leaves.",
      NULL,
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  return rt_flags_parse(&spec, argc, argv);
}

/* Walks the leaves: they tile perm, in order. The client checked the
 * tree (every index in range), and hands back the nodes and leaves asked
 * for; a renderer that asks for fewer must look before it walks. Prints
 * how coherent the groups are. */
static void walk_leaves(const rt_tree_t *t, const float *d) {
  double widest_sum = 0, widest_max = 0;
  uint32_t groups = 0;
  for (uint32_t l = 0; t->first && t->leaves && l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    const uint32_t *rays = t->perm + t->first[node];
    if (t->count[node] < 2)
      continue;
    double w = trace_group(d, rays, t->count[node]);
    widest_sum += w;
    widest_max = w > widest_max ? w : widest_max;
    groups++;
  }
  printf("coherence       widest ray-to-mean angle in a leaf: mean %.2f deg, "
         "max %.2f deg over %u groups\n",
         groups ? widest_sum / groups : 0.0, widest_max, groups);
}

int main(int argc, char **argv) {
  rt_flags_conn_t conn = RT_FLAGS_CONN_DEFAULT;
  size_t n = 1u << 20;
  rt_options_t opt;
  rt_options_default(&opt); /* leaf_size 64, max_depth 11, tight bounds */
  int rc = parse_flags(argc, argv, &conn, &n, &opt);
  if (rc != RT_FLAGS_RUN)
    return rc;
  float *o = malloc(12 * n + 12), *d = malloc(12 * n + 12);
  if (!o || !d)
    return 1;
  make_rays(o, d, n);

  rt_error_t err;
  rt_client_t *c = rt_flags_connect(&conn, &err);
  if (c == NULL) {
    fprintf(stderr, "raytree-example: %s: %s\n", rt_code_name(err.code),
            err.msg);
    return 1;
  }
  rt_batch_t batch = {o, d, n};
  rt_tree_t t;
  double t0 = wall_s();
  if (rt_client_build(c, &batch, &opt, &t, &err) != RT_EOK) {
    fprintf(stderr, "raytree-example: %s: %s\n", rt_code_name(err.code),
            err.msg);
    return 1;
  }
  double round_trip = wall_s() - t0;
  printf("rays            %u (AO rays on a box)\n", t.n_rays);
  printf("tree            %u nodes, %u leaves, depth %u, %.1f rays a leaf\n",
         t.n_nodes, t.n_leaves, t.depth,
         t.n_leaves ? (double)t.n_valid / t.n_leaves : 0.0);
  printf("round trip      %.2f ms (engine %.2f ms on the daemon's device)\n",
         round_trip * 1e3, t.timings.total * 1e3);
  walk_leaves(&t, d);
  rt_tree_free(&t);
  rt_client_close(c);
  free(o);
  free(d);
  return 0;
}
