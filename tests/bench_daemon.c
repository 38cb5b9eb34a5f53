/* bench_daemon: round-trip latency over the Unix socket against the
 * engine's own build time, for 64K, 1M and 4M rays (make bench). Starts
 * the real daemon (tests/daemon.c) and measures with the C client; every
 * answer's first one is checked against the reference builder. Writes
 * DIR/daemon.md and DIR/daemon.json. */
#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "daemon.h"
#include "engine.h"
#include "rays.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "util.h"

static void usage(FILE *f) {
  fprintf(f, "usage: bench_daemon [--out DIR]\n"
             "  Starts raytreed beside this program and times round trips of "
             "64K, 1M and 4M rays.\n"
             "  --out DIR   also write DIR/daemon.md and DIR/daemon.json "
             "(default: stdout only)\n"
             "  --help, --version\n");
}

int main(int argc, char **argv) {
  const char *out = NULL;
  for (int i = 1; i < argc; i++) {
    if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h")) {
      usage(stdout);
      return 0;
    } else if (!strcmp(argv[i], "--version")) {
      printf("bench_daemon %s\n", RT_VERSION);
      return 0;
    } else if (!strcmp(argv[i], "--out") && i + 1 < argc)
      out = argv[++i];
    else {
      fprintf(stderr, "bench_daemon: unknown option or missing value '%s' "
                      "(see --help)\n",
              argv[i]);
      return 2;
    }
  }
  rt_daemon_locate(argv[0]);
  if (out)
    mkdir(out, 0777);
  char load_path[4200];
  rt_sibling_path(argv[0], "raytree-load", load_path, sizeof(load_path));
  rt_daemon_t d;
  if (rt_daemon_start(&d, NULL) < 0)
    return 1;
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d.socket, &err);
  if (c == NULL) {
    fprintf(stderr, "bench_daemon: %s\n", err.msg);
    return 1;
  }
  char dev[256] = "";
  rt_client_device(c, dev, sizeof(dev), &err);
  const size_t sizes[] = {65536, 1048576, 4194304};
  const int reps[] = {31, 11, 5};
  double rtt_ms[3], eng_ms[3];
  int wrong = 0;
  for (int s = 0; s < 3; s++) {
    rt_rays_t r;
    rt_rays_alloc(&r, sizes[s]);
    rt_rays_generate(&r, RT_DIST_UNIFORM, 1);
    rt_batch_t b = rt_rays_batch(&r);
    rt_options_t opt;
    rt_options_default(&opt);
    double rt_v[64], eng_v[64];
    for (int i = -1; i < reps[s]; i++) { /* i = -1: warm-up, checked */
      rt_tree_t t;
      double t0 = rt_now_s();
      if (rt_client_build(c, &b, &opt, &t, &err) != RT_EOK) {
        fprintf(stderr, "bench_daemon: %s\n", err.msg);
        return 1;
      }
      double dt = rt_now_s() - t0;
      if (i < 0) {
        rt_tree_t ref;
        char msg[256];
        rt_reference_build(&b, &opt, &ref, &err);
        if (rt_tree_diff(&t, &ref, msg, sizeof(msg))) {
          fprintf(stderr, "bench_daemon: WRONG answer at n=%zu: %s\n", sizes[s],
                  msg);
          wrong++;
        }
        rt_tree_free(&ref);
      } else {
        rt_v[i] = dt * 1e3;
        eng_v[i] = t.timings.total * 1e3;
      }
      rt_tree_free(&t);
    }
    rtt_ms[s] = rt_median(rt_v, (size_t)(reps[s]));
    eng_ms[s] = rt_median(eng_v, (size_t)(reps[s]));
    rt_rays_free(&r);
    fprintf(stderr, "bench_daemon: n=%zu round trip %.2f ms, engine %.2f ms\n",
            sizes[s], rtt_ms[s], eng_ms[s]);
  }
  /* Under load (SPEC section 11's harness): 8 connections x 4 in flight,
   * 256K-ray batches, against the engine's single-batch rate at 256K
   * measured just before on the same daemon. */
  double single_rate = 0, load_rate = 0, load_p99 = 0;
  {
    rt_rays_t r;
    rt_rays_alloc(&r, 262144);
    rt_rays_generate(&r, RT_DIST_UNIFORM, 1000);
    rt_batch_t b = rt_rays_batch(&r);
    rt_options_t opt;
    rt_options_default(&opt);
    double eng[11];
    for (int i = -1; i < 11; i++) {
      rt_tree_t t;
      if (rt_client_build(c, &b, &opt, &t, &err) != RT_EOK)
        return 1;
      if (i >= 0)
        eng[i] = t.timings.total;
      rt_tree_free(&t);
    }
    single_rate = 262144 / rt_median(eng, (size_t)(11));
    rt_rays_free(&r);
    char cmd[8600], line[4096] = "";
    snprintf(cmd, sizeof(cmd),
             "%s --socket %s --connections 8 --inflight 4 --rays 262144 "
             "--duration 10 --json 2>/dev/null",
             load_path, d.socket);
    FILE *p = popen(cmd, "r");
    if (p == NULL || fgets(line, sizeof(line), p) == NULL) {
      fprintf(stderr, "bench_daemon: raytree-load gave no report\n");
      return 1;
    }
    if (pclose(p) != 0)
      wrong++;
    const char *rs = strstr(line, "\"rays_per_s\": ");
    const char *p99 = strstr(line, "\"p99\": ");
    load_rate = rs ? atof(rs + 14) : 0;
    load_p99 = p99 ? atof(p99 + 7) : 0;
    fprintf(stderr, "bench_daemon: load %s", line);
  }
  rt_client_close(c);
  rt_daemon_stop(&d, SIGTERM);

  char date[64];
  time_t now = time(NULL);
  strftime(date, sizeof(date), "%Y-%m-%d %H:%M:%S %Z", localtime(&now));
  FILE *f = stdout; /* pass 0: stdout; pass 1: DIR/daemon.md */
  char path[4096];
  for (int pass = 0; pass < 2; pass++) {
    if (pass == 1) {
      if (!out)
        break;
      snprintf(path, sizeof(path), "%s/daemon.md", out);
      if ((f = fopen(path, "w")) == NULL)
        return 1;
    }
    fprintf(f,
            "# Daemon round trip\n\nDevice: %s. Date: %s. Uniform rays, "
            "default options, one connection over the Unix socket, the C "
            "client; medians of 31 / 11 / 5 warm requests measured in one "
            "run. Round trip: send the rays, receive and decode every "
            "array. Engine: the build alone (`timings.total`).\n\n",
            dev, date);
    fprintf(f, "| n | round trip ms | engine ms | round trip / engine | "
               "overhead ms |\n| ---: | ---: | ---: | ---: | ---: |\n");
    for (int s = 0; s < 3; s++)
      fprintf(f, "| %zu | %.2f | %.2f | %.2f | %.2f |\n", sizes[s], rtt_ms[s],
              eng_ms[s], rtt_ms[s] / eng_ms[s], rtt_ms[s] - eng_ms[s]);
    fprintf(f,
            "\nTargets: a 1M round trip at most 2x the engine build "
            "(measured %.2fx); a 64K round trip at most 2 ms (measured "
            "%.2f ms).\n",
            rtt_ms[1] / eng_ms[1], rtt_ms[0]);
    fprintf(f,
            "\n## Under load\n\n`raytree-load --connections 8 --inflight 4 "
            "--rays 262144 --duration 10`: sustained %.3g rays/s, p99 latency "
            "%.1f ms, against the engine's single-batch rate of %.3g rays/s "
            "at 256K (median of 11 builds, same daemon, just before): %.0f%% "
            "(target: at least 70%%).\n",
            load_rate, load_p99, single_rate, 100 * load_rate / single_rate);
    if (pass == 1)
      fclose(f);
  }
  if (out) {
    snprintf(path, sizeof(path), "%s/daemon.json", out);
    if ((f = fopen(path, "w")) == NULL)
      return 1;
    fprintf(f, "{\"device\": \"%s\", \"date\": \"%s\", \"rows\": [", dev, date);
    for (int s = 0; s < 3; s++)
      fprintf(f, "%s{\"n\": %zu, \"round_trip_ms\": %.4f, \"engine_ms\": %.4f}",
              s ? ", " : "", sizes[s], rtt_ms[s], eng_ms[s]);
    fprintf(f,
            "], \"load\": {\"rays_per_s\": %.1f, \"p99_ms\": %.3f, "
            "\"single_batch_rays_per_s\": %.1f}, \"wrong\": %d}\n",
            load_rate, load_p99, single_rate, wrong);
    fclose(f);
    printf("wrote %s/daemon.md, %s/daemon.json\n", out, out);
  }
  return wrong ? 1 : 0;
}
