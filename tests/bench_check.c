/* bench_check: what the C client's check of every answer (rt_tree_check,
 * every answer) costs against the round trip it is part of. Starts the
 * real daemon beside this program, builds 1M rays (or --rays N) under a
 * few options, and for each prints the median round trip of
 * rt_client_build (which checks the answer) and the median time of
 * rt_tree_check alone on the tree that came back, over --rounds rounds.
 * The check must stay under 2 % of the round trip.
 *
 *   build/bench_check [--rays N] [--rounds R] */
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "client/rays/rays.h"
#include "proto/util.h"
#include "raytree/client.h"
#include "tests/support/daemon.h"

static int by_value(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return x < y ? -1 : x > y;
}

static double median(double *v, int n) {
  qsort(v, (size_t)n, sizeof(*v), by_value);
  return n % 2 ? v[n / 2] : (v[n / 2 - 1] + v[n / 2]) / 2;
}

/* One option set: rounds of build, then check; returns the ratio. */
static double bench(rt_client_t *c, const rt_rays_t *rays,
                    const rt_options_t *opt, const char *name, int rounds) {
  double rtt[64], chk[64];
  rt_batch_t b = rt_rays_batch(rays);
  uint32_t nodes = 0;
  for (int r = 0; r < rounds; r++) {
    rt_tree_t t;
    rt_error_t err;
    double t0 = rt_now_s();
    if (rt_client_build(c, &b, opt, &t, &err) != RT_EOK) {
      fprintf(stderr, "bench_check: %s: %s\n", name, err.msg);
      exit(1);
    }
    double t1 = rt_now_s();
    if (rt_tree_check(&t, &err) != RT_EOK) {
      fprintf(stderr, "bench_check: %s: a real tree fails: %s\n", name,
              err.msg);
      exit(1);
    }
    rtt[r] = t1 - t0;
    chk[r] = rt_now_s() - t1;
    nodes = t.n_nodes;
    rt_tree_free(&t);
  }
  double m_rtt = median(rtt, rounds), m_chk = median(chk, rounds);
  printf("%-28s %8u nodes  round trip %8.2f ms  check %6.3f ms  %5.2f %%\n",
         name, nodes, 1e3 * m_rtt, 1e3 * m_chk, 100 * m_chk / m_rtt);
  return m_chk / m_rtt;
}

int main(int argc, char **argv) {
  size_t n = 1u << 20;
  int rounds = 9;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!strcmp(argv[i], "--rays"))
      n = (size_t)strtoull(argv[i + 1], NULL, 10);
    else if (!strcmp(argv[i], "--rounds"))
      rounds = atoi(argv[i + 1]);
  }
  if (rounds < 1 || rounds > 64 || n == 0) {
    fprintf(stderr, "usage: bench_check [--rays N] [--rounds 1..64]\n");
    return 2;
  }
  rt_daemon_locate(argv[0]);
  rt_daemon_t d;
  rt_rays_t rays;
  if (rt_rays_alloc(&rays, n) < 0 || rt_daemon_start(&d, NULL) < 0)
    return 1;
  rt_rays_generate(&rays, RT_DIST_UNIFORM, 7);
  rt_error_t err;
  rt_client_t *c = rt_client_connect_timeout(d.socket, 120000, &err);
  if (c == NULL)
    return 1;
  rt_options_t opt;
  rt_options_default(&opt);
  double worst = bench(c, &rays, &opt, "default (leaf_size 64)", rounds);
  opt.leaf_size = 1;
  opt.want |= RT_WANT_NODE_BOUNDS;
  double r = bench(c, &rays, &opt, "leaf_size 1, node bounds", rounds);
  worst = r > worst ? r : worst;
  rt_options_default(&opt);
  opt.leaf_order = RT_LEAF_ORDER_INDEX;
  r = bench(c, &rays, &opt, "leaf_order index", rounds);
  worst = r > worst ? r : worst;
  printf("worst: the check is %.2f %% of a %zu-ray round trip (medians of "
         "%d rounds)\n",
         100 * worst, n, rounds);
  rt_client_close(c);
  rt_daemon_stop(&d, SIGTERM);
  rt_rays_free(&rays);
  return worst <= 0.02 ? 0 : 1;
}
