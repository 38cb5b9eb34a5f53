/* raytree-load: the load harness of SPEC section 11. Opens --connections
 * connections, keeps --inflight builds in flight on each (one thread a
 * connection, the blocking C client), checks every answer for a valid
 * permutation with a tiling leaf list, and reports requests/s, rays/s,
 * bytes/s, latency (min, mean, stdev, percentiles, a histogram) and errors
 * by code, as text or one JSON object.
 *
 * Closed loop by default: each connection sends as soon as an answer frees
 * a slot. With --rate R it is open loop, as wrk2 is: sends are scheduled at
 * R requests/s over all connections, and latency is measured from each
 * request's scheduled time, so a daemon that falls behind shows its queueing
 * in the latency instead of slowing the sender down (coordinated omission).
 *
 * Exits 1 if any answer was wrong or no build was answered at all (a
 * daemon that cannot be reached is a failed run), 2 on bad flags. */
#include <math.h>
#include <poll.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "check.h"
#include "rays.h"
#include "raytree/client.h"
#include "raytree/version.h"
#include "util.h"

/* Upper bounds (ms) of the latency histogram's buckets; one more bucket
 * holds the rest. */
static const double hist_bounds_ms[] = {0.1, 0.2, 0.5, 1,    2,    5,
                                        10,  20,  50,  100,  200,  500,
                                        1e3, 2e3, 5e3, 10e3, 30e3, 60e3};
#define N_HIST (sizeof(hist_bounds_ms) / sizeof(*hist_bounds_ms) + 1)

typedef struct {
  const char *socket_path, *tcp_host;
  int tcp_port, connections, inflight, json;
  int shm; /* --shm: rays and answers through a shared-memory region */
  size_t rays;
  int dist;
  rt_options_t opt;
  double duration; /* seconds, when > 0 */
  long requests;   /* total, when > 0 */
  double rate;     /* open loop: requests/s over all connections, when > 0 */
  int timeout_ms;  /* of connecting and of each call */
} load_cfg_t;

/* What one connection's thread measured. */
typedef struct {
  const load_cfg_t *cfg;
  int index;
  pthread_t thread;
  double *lat_ms; /* one per answered request */
  size_t n_lat, cap_lat;
  uint64_t rays;           /* rays in answered builds */
  uint64_t bytes_sent;     /* frames of the builds sent */
  uint64_t bytes_received; /* data sections of the trees answered */
  double engine_s;         /* the builds' own times (timings.total) */
  uint64_t errors[RT_E_COUNT + 1];
  uint64_t wrong;
  char first_wrong[256];
  char first_error[600]; /* the first refusal or failure, with its code */
  double t_end;          /* when the thread finished, rt_now_s's clock */
} worker_t;

static atomic_long requests_left; /* with --requests: builds not yet sent */
static atomic_long answered;      /* for the progress line */
static atomic_int stop_sending;
static double t_start;

/* May this thread send one more build? */
static int take_request(const load_cfg_t *cfg) {
  if (atomic_load(&stop_sending))
    return 0;
  if (cfg->duration > 0 && rt_now_s() - t_start >= cfg->duration)
    return 0;
  if (cfg->requests > 0 && atomic_fetch_sub(&requests_left, 1) <= 0)
    return 0;
  return 1;
}

/* Is there work left to send (without taking it)? */
static int take_request_pending(const load_cfg_t *cfg) {
  if (atomic_load(&stop_sending))
    return 0;
  if (cfg->duration > 0 && rt_now_s() - t_start >= cfg->duration)
    return 0;
  if (cfg->requests > 0 && atomic_load(&requests_left) <= 0)
    return 0;
  return 1;
}

static void record_latency(worker_t *w, double ms) {
  if (w->n_lat == w->cap_lat) {
    size_t cap = w->cap_lat ? 2 * w->cap_lat : 1024;
    double *p = realloc(w->lat_ms, cap * sizeof(double));
    if (p == NULL)
      return;
    w->lat_ms = p;
    w->cap_lat = cap;
  }
  w->lat_ms[w->n_lat++] = ms;
}

static rt_client_t *connect_cfg(const load_cfg_t *cfg, rt_error_t *err) {
  return cfg->socket_path
             ? rt_client_connect_timeout(cfg->socket_path, cfg->timeout_ms,
                                         err)
             : rt_client_connect_tcp_timeout(cfg->tcp_host, cfg->tcp_port,
                                             cfg->timeout_ms, err);
}

/* Bytes of a tree's arrays, as they came in the data section. */
static uint64_t tree_bytes(const rt_tree_t *t) {
  uint64_t b = 0;
#define XX(field, type, dtype, n, per, want)                                   \
  if (t->field)                                                                \
    b += (uint64_t)sizeof(type) * (per) * t->n;
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  return b;
}

/* Sleeps until `until` (rt_now_s's clock). */
/* Sleeps until `until`, in slices of at most 50 ms, and stops early once
 * there is nothing left to send (the requests all taken, the duration
 * over): a slow rate never outlives the run. */
static void sleep_until(const load_cfg_t *cfg, double until) {
  double left;
  while ((left = until - rt_now_s()) > 0 && take_request_pending(cfg))
    usleep((useconds_t)((left < 0.05 ? left : 0.05) * 1e6));
}

/* --shm: one region per connection, the rays written into it once, then
 * one output area per build in flight, reused in turn (answers come in
 * order, so the oldest area is free again once its answer is read). */
typedef struct {
  rt_region_t *region;
  rt_shm_batch_t batch; /* the rays; out_offset of area 0 */
} shm_rays_t;

static rt_code_t shm_setup(rt_client_t *c, const load_cfg_t *cfg,
                           const rt_rays_t *r, shm_rays_t *sr,
                           rt_error_t *err) {
  size_t n = r->n;
  uint64_t rays = (24 * (uint64_t)n + 63) / 64 * 64;
  uint64_t area = (rt_shm_out_bytes(n, &cfg->opt) + 63) / 64 * 64;
  sr->region = rt_client_region_new(c, rays + area * cfg->inflight, err);
  if (sr->region == NULL)
    return err->code;
  uint8_t *base = rt_region_data(sr->region);
  memcpy(base, r->origins, 12 * n);
  memcpy(base + 12 * n, r->directions, 12 * n);
  sr->batch = (rt_shm_batch_t){n, 0, 12 * n, rays, area};
  return RT_EOK;
}

/* Sends one build: inline, or through area `slot` of the region. */
static rt_code_t send_one(rt_client_t *c, const load_cfg_t *cfg,
                          const rt_batch_t *b, const shm_rays_t *sr, int slot,
                          rt_error_t *err) {
  if (!cfg->shm)
    return rt_client_send_build(c, b, &cfg->opt, NULL, err);
  rt_shm_batch_t sb = sr->batch;
  sb.out_offset += (uint64_t)slot * sb.out_size;
  return rt_client_send_build_shm(c, sr->region, &sb, &cfg->opt, NULL, err);
}

/* Connects, and with --shm registers the region: NULL with err. */
static rt_client_t *connect_worker(const load_cfg_t *cfg, const rt_rays_t *r,
                                   shm_rays_t *sr, rt_error_t *err) {
  rt_client_t *c = connect_cfg(cfg, err);
  rt_client_region_free(NULL, sr->region, err); /* the last connection's */
  sr->region = NULL;
  if (c != NULL && cfg->shm && shm_setup(c, cfg, r, sr, err) != RT_EOK) {
    rt_client_close(c);
    c = NULL;
  }
  return c;
}

static void *worker_main(void *arg) {
  worker_t *w = arg;
  const load_cfg_t *cfg = w->cfg;
  rt_error_t err;
  rt_rays_t rays;
  if (rt_rays_alloc(&rays, cfg->rays) < 0)
    return NULL;
  rt_rays_generate(&rays, (rt_dist_t)cfg->dist, 1000 + (uint64_t)w->index);
  shm_rays_t sr = {NULL, {0}};
  rt_client_t *c = connect_worker(cfg, &rays, &sr, &err);
  if (c == NULL) {
    w->errors[err.code < RT_E_COUNT ? err.code : RT_E_COUNT]++;
    fprintf(stderr, "raytree-load: connection %d: %s: %s\n", w->index,
            rt_code_name(err.code), err.msg);
    rt_rays_free(&rays);
    return NULL;
  }
  rt_batch_t b = rt_rays_batch(&rays);
  /* Open loop: this connection's share of the rate, its sends spread
   * evenly over the connections' phases. */
  double period = cfg->rate > 0 ? cfg->connections / cfg->rate : 0;
  double next_send = t_start + period * w->index / cfg->connections;
  /* Send times (scheduled times, open loop) of the builds in flight,
   * oldest first: answers come in request order. */
  double *sent = calloc((size_t)cfg->inflight, sizeof(double));
  int head = 0, in_flight = 0, broken = 0;
  for (;;) {
    while (!broken && in_flight < cfg->inflight) {
      if (period > 0 && rt_now_s() < next_send) {
        /* Not due yet: take an answer if one comes first. */
        double left = next_send - rt_now_s();
        struct pollfd pfd = {rt_client_fd(c), POLLIN, 0};
        if (in_flight > 0 &&
            poll(&pfd, 1, left < 1 ? (int)(left * 1e3) + 1 : 1000) > 0)
          break;
        if (in_flight == 0)
          sleep_until(cfg, next_send);
        if (!take_request_pending(cfg))
          break;
        if (rt_now_s() < next_send)
          continue;
      }
      if (!take_request(cfg))
        break;
      double t_send = rt_now_s(); /* latency counts the upload too */
      if (send_one(c, cfg, &b, &sr, (head + in_flight) % cfg->inflight,
                   &err) != RT_EOK) {
        w->errors[err.code < RT_E_COUNT ? err.code : RT_E_COUNT]++;
        broken = 1;
        break;
      }
      w->bytes_sent += 24 + (cfg->shm ? 0 : 24 * (uint64_t)cfg->rays);
      sent[(head + in_flight++) % cfg->inflight] =
          period > 0 ? next_send : t_send;
      next_send += period;
    }
    if (in_flight == 0 && (broken || !take_request_pending(cfg)))
      break;
    if (in_flight == 0)
      continue;
    rt_tree_t t;
    rt_code_t rc = rt_client_recv_build(c, NULL, &t, &err);
    double ms = (rt_now_s() - sent[head]) * 1e3;
    head = (head + 1) % cfg->inflight;
    in_flight--;
    atomic_fetch_add(&answered, 1);
    if (rc == RT_EOK) {
      char msg[256];
      record_latency(w, ms);
      w->rays += t.n_rays;
      w->bytes_received += 24 + (cfg->shm ? 0 : tree_bytes(&t));
      w->engine_s += t.timings.total;
      if (rt_check_answer(&t, cfg->rays, msg, sizeof(msg)) ||
          (cfg->opt.leaf_order == RT_LEAF_ORDER_INDEX &&
           rt_check_index_order(&t, msg, sizeof(msg)))) {
        if (w->wrong++ == 0)
          snprintf(w->first_wrong, sizeof(w->first_wrong), "%s", msg);
      }
      if (!cfg->shm) /* a shared-memory answer is a view of the region */
        rt_tree_free(&t);
    } else {
      w->errors[rc < RT_E_COUNT ? rc : RT_E_COUNT]++;
      if (!w->first_error[0])
        snprintf(w->first_error, sizeof(w->first_error), "%s: %s",
                 rt_code_name(rc), err.msg);
      if (rc == RT_EIO || rc == RT_EPROTOCOL || broken) {
        /* The connection is gone, and the builds in flight on it with it.
         * Builds are idempotent: reconnect (behind a load balancer, to a
         * live daemon) and go on while there is work left. */
        w->errors[rc] += (uint64_t)in_flight;
        atomic_fetch_add(&answered, in_flight);
        in_flight = 0;
        head = 0;
        broken = 0;
        rt_client_close(c);
        c = NULL;
        for (int tries = 0;
             tries < 50 && c == NULL && !atomic_load(&stop_sending); tries++)
          if ((c = connect_worker(cfg, &rays, &sr, &err)) == NULL)
            usleep(100000);
        if (c == NULL)
          break;
        continue;
      }
    }
  }
  free(sent);
  rt_rays_free(&rays);
  rt_client_close(c);
  rt_client_region_free(NULL, sr.region, &err); /* unmapped with c */
  w->t_end = rt_now_s();
  return NULL;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return x < y ? -1 : x > y;
}

/* The p-th percentile (0..100) of sorted v by nearest rank. */
static double percentile(const double *v, size_t n, double p) {
  if (n == 0)
    return 0;
  size_t k = (size_t)ceil(p / 100.0 * (double)n);
  return v[k == 0 ? 0 : k - 1];
}

static void usage(FILE *f) {
  fprintf(f,
          "usage: raytree-load [--socket PATH | --tcp [HOST:]PORT]\n"
          "                    [--connections N] [--inflight M] [--rays N]\n"
          "                    [--distribution NAME] [--leaf-size N] "
          "[--max-depth D]\n"
          "                    [--leaf-order key|index]\n"
          "                    [--duration SECONDS | --requests N] [--rate R]\n"
          "                    [--timeout SECONDS] [--shm] [--json]\n"
          "  --socket PATH       the daemon's Unix socket (default %s)\n"
          "  --tcp [HOST:]PORT   TCP instead (HOST defaults to 127.0.0.1)\n"
          "  --connections N     connections, one thread each (default 8)\n"
          "  --inflight M        builds in flight on each (default 4)\n"
          "  --rays N            rays a build (default 262144)\n"
          "  --distribution NAME uniform, camera, hemisphere, directional, "
          "clustered\n"
          "                      or pixels (the camera's rays in pixel "
          "order)\n"
          "                      (default uniform)\n"
          "  --leaf-size N, --max-depth D   build options (default 64, 11)\n"
          "  --leaf-order key|index         rays inside a leaf by key or by "
          "index\n"
          "                                 (default key)\n"
          "  --duration SECONDS  run this long (default 10)\n"
          "  --requests N        or send this many builds in all\n"
          "  --rate R            open loop: R requests/s over all "
          "connections, latency from\n"
          "                      each request's scheduled send time "
          "(default: closed loop)\n"
          "  --timeout SECONDS   of connecting and of each answer (default "
          "%d)\n"
          "  --shm               rays and answers through a shared-memory "
          "region per\n"
          "                      connection (Unix socket only): no array "
          "on the socket\n"
          "  --json              one JSON object instead of text\n"
          "  --help, --version\n"
          "Exits 1 when an answer was wrong or nothing was answered, 2 on bad "
          "flags.\n",
          RT_DEFAULT_SOCKET, RT_CLIENT_TIMEOUT_MS / 1000);
}

/* A number of seconds > 0 (at most a day), or exit 2. */
static double seconds_flag(const char *flag, const char *v) {
  char *end;
  double x = v ? strtod(v, &end) : 0;
  /* Under 1 ms a --timeout rounds to 0 ms, which waits for ever. */
  if (!v || *end || end == v || !(x >= 1e-3 && x <= 86400)) {
    fprintf(stderr, "raytree-load: %s takes seconds in 0.001 .. 86400, got "
                    "'%s'\n",
            flag, v ? v : "");
    exit(2);
  }
  return x;
}

static long positive(const char *flag, const char *v, long most) {
  char *end;
  long x = v ? strtol(v, &end, 10) : 0;
  if (!v || *end || x < 1 || x > most) {
    fprintf(stderr, "raytree-load: %s takes a number in 1 .. %ld, got '%s'\n",
            flag, most, v ? v : "");
    exit(2);
  }
  return x;
}

int main(int argc, char **argv) {
  load_cfg_t cfg = {0};
  cfg.connections = 8;
  cfg.inflight = 4;
  cfg.rays = 262144;
  cfg.dist = RT_DIST_UNIFORM;
  cfg.timeout_ms = RT_CLIENT_TIMEOUT_MS;
  rt_options_default(&cfg.opt);
  static char host[256];
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      usage(stdout);
      return 0;
    } else if (!strcmp(a, "--version")) {
      printf("raytree-load %s\n", RT_VERSION);
      return 0;
    } else if (!strcmp(a, "--json")) {
      cfg.json = 1;
      continue;
    } else if (!strcmp(a, "--shm")) {
      cfg.shm = 1;
      continue;
    }
    i++;
    static const char *const valued[] = {
        "--socket",    "--tcp",       "--connections", "--inflight",
        "--rays",      "--distribution", "--leaf-size", "--max-depth",
        "--leaf-order",
        "--duration",  "--requests",  "--rate",        "--timeout"};
    int known = 0;
    for (size_t k = 0; k < sizeof(valued) / sizeof(*valued); k++)
      known |= !strcmp(a, valued[k]);
    if (!known) {
      fprintf(stderr, "raytree-load: unknown option '%s' (see --help)\n", a);
      return 2;
    }
    if (v == NULL) {
      fprintf(stderr, "raytree-load: %s needs a value (see --help)\n", a);
      return 2;
    }
    if (!strcmp(a, "--socket"))
      cfg.socket_path = v;
    else if (!strcmp(a, "--tcp")) {
      if (rt_parse_hostport(v, "127.0.0.1", host, sizeof(host),
                            &cfg.tcp_port) < 0) {
        fprintf(stderr, "raytree-load: --tcp takes [HOST:]PORT, got '%s'\n",
                v);
        return 2;
      }
      cfg.tcp_host = host;
    } else if (!strcmp(a, "--connections"))
      cfg.connections = (int)positive(a, v, 4096);
    else if (!strcmp(a, "--inflight"))
      cfg.inflight = (int)positive(a, v, 1024);
    else if (!strcmp(a, "--rays"))
      cfg.rays = (size_t)positive(a, v, 1L << 30);
    else if (!strcmp(a, "--distribution")) {
      if (!v || (cfg.dist = rt_dist_parse(v)) < 0) {
        fprintf(stderr, "raytree-load: unknown distribution '%s'\n",
                v ? v : "");
        return 2;
      }
    } else if (!strcmp(a, "--leaf-size"))
      cfg.opt.leaf_size = (uint32_t)positive(a, v, 1L << 31);
    else if (!strcmp(a, "--max-depth")) {
      char *end;
      long d = v ? strtol(v, &end, 10) : -1;
      if (!v || *end || d < 0 || d > RT_MAX_DEPTH) {
        fprintf(stderr, "raytree-load: --max-depth takes 0 .. %d\n",
                RT_MAX_DEPTH);
        return 2;
      }
      cfg.opt.max_depth = (uint32_t)d;
    } else if (!strcmp(a, "--leaf-order")) {
      if (strcmp(v, "key") && strcmp(v, "index")) {
        fprintf(stderr, "raytree-load: --leaf-order takes key or index, "
                        "got '%s'\n",
                v);
        return 2;
      }
      cfg.opt.leaf_order =
          strcmp(v, "index") ? RT_LEAF_ORDER_KEY : RT_LEAF_ORDER_INDEX;
    } else if (!strcmp(a, "--duration"))
      cfg.duration = seconds_flag(a, v);
    else if (!strcmp(a, "--timeout"))
      cfg.timeout_ms = (int)(seconds_flag(a, v) * 1e3 + 0.5);
    else if (!strcmp(a, "--rate")) {
      char *end;
      cfg.rate = v ? strtod(v, &end) : 0;
      /* Below one build in 1,000 s a run is a hang, not a load. */
      if (!v || *end || !(cfg.rate >= 1e-3 && cfg.rate <= 1e6)) {
        fprintf(stderr, "raytree-load: --rate takes requests/s in 0.001 .. "
                        "1e6, got '%s'\n",
                v ? v : "");
        return 2;
      }
    } else if (!strcmp(a, "--requests"))
      cfg.requests = positive(a, v, 1L << 40);
    else {
      fprintf(stderr, "raytree-load: unknown option '%s' (see --help)\n", a);
      return 2;
    }
  }
  if (cfg.socket_path && cfg.tcp_host) {
    fprintf(stderr, "raytree-load: give --socket or --tcp, not both\n");
    return 2;
  }
  if (cfg.tcp_host == NULL && cfg.socket_path == NULL)
    cfg.socket_path = RT_DEFAULT_SOCKET;
  if (cfg.shm && cfg.tcp_host) {
    fprintf(stderr, "raytree-load: --shm needs the Unix socket (--socket): "
                    "descriptors cannot travel over TCP\n");
    return 2;
  }
  if (cfg.duration > 0 && cfg.requests > 0) {
    fprintf(stderr, "raytree-load: give --duration or --requests, not both\n");
    return 2;
  }
  if (cfg.duration <= 0 && cfg.requests <= 0)
    cfg.duration = 10;
  atomic_store(&requests_left, cfg.requests);

  worker_t *w = calloc((size_t)cfg.connections, sizeof(*w));
  t_start = rt_now_s();
  for (int i = 0; i < cfg.connections; i++) {
    w[i].cfg = &cfg;
    w[i].index = i;
    pthread_create(&w[i].thread, NULL, worker_main, &w[i]);
  }
  /* The progress line, once a second, while the workers run. */
  double last = t_start;
  for (;;) {
    usleep(100000);
    int done = 1;
    for (int i = 0; i < cfg.connections; i++) {
      if (w[i].thread == 0)
        continue; /* joined already */
      if (pthread_tryjoin_np(w[i].thread, NULL) == 0)
        w[i].thread = 0;
      else
        done = 0;
    }
    double t = rt_now_s();
    if (t - last >= 1.0 || done) {
      fprintf(stderr, "\rraytree-load: %.0f s, %ld answers, %.1f answers/s ",
              t - t_start, atomic_load(&answered),
              (double)atomic_load(&answered) / (t - t_start));
      last = t;
    }
    if (done)
      break;
  }
  for (int i = 0; i < cfg.connections; i++)
    if (w[i].thread)
      pthread_join(w[i].thread, NULL);
  /* The run lasted until its last thread finished (not until the loop
   * above noticed, up to 0.1 s later). */
  double t_last = t_start;
  for (int i = 0; i < cfg.connections; i++)
    t_last = w[i].t_end > t_last ? w[i].t_end : t_last;
  double seconds = t_last > t_start ? t_last - t_start : rt_now_s() - t_start;
  fprintf(stderr, "\n");

  size_t n_lat = 0;
  uint64_t rays = 0, wrong = 0, errors[RT_E_COUNT + 1] = {0};
  uint64_t sent_bytes = 0, received_bytes = 0;
  double engine_s = 0;
  for (int i = 0; i < cfg.connections; i++) {
    engine_s += w[i].engine_s;
    n_lat += w[i].n_lat;
    rays += w[i].rays;
    wrong += w[i].wrong;
    sent_bytes += w[i].bytes_sent;
    received_bytes += w[i].bytes_received;
    for (int e = 0; e <= RT_E_COUNT; e++)
      errors[e] += w[i].errors[e];
    if (w[i].wrong)
      fprintf(stderr,
              "raytree-load: connection %d: %llu wrong answers, the "
              "first: %s\n",
              i, (unsigned long long)w[i].wrong, w[i].first_wrong);
    if (w[i].first_error[0])
      fprintf(stderr, "raytree-load: connection %d: the first error: %s\n", i,
              w[i].first_error);
  }
  double *lat = malloc((n_lat ? n_lat : 1) * sizeof(double));
  size_t k = 0;
  for (int i = 0; i < cfg.connections; i++) {
    if (w[i].n_lat > 0) /* lat_ms is NULL on a connection with none */
      memcpy(lat + k, w[i].lat_ms, w[i].n_lat * sizeof(double));
    k += w[i].n_lat;
    free(w[i].lat_ms);
  }
  qsort(lat, n_lat, sizeof(double), cmp_double);
  double sum = 0, sum2 = 0;
  uint64_t hist[N_HIST] = {0};
  for (size_t i = 0; i < n_lat; i++) {
    sum += lat[i];
    size_t b = 0;
    while (b < N_HIST - 1 && lat[i] > hist_bounds_ms[b])
      b++;
    hist[b]++;
  }
  double mean = n_lat ? sum / (double)n_lat : 0;
  for (size_t i = 0; i < n_lat; i++)
    sum2 += (lat[i] - mean) * (lat[i] - mean);
  double stdev = n_lat > 1 ? sqrt(sum2 / (double)(n_lat - 1)) : 0;
  double p50 = percentile(lat, n_lat, 50), p90 = percentile(lat, n_lat, 90),
         p99 = percentile(lat, n_lat, 99), p999 = percentile(lat, n_lat, 99.9),
         mn = n_lat ? lat[0] : 0, mx = n_lat ? lat[n_lat - 1] : 0;
  const char *mode = cfg.rate > 0 ? "open" : "closed";
  if (cfg.json) {
    printf("{\"requests\": %zu, \"rays\": %llu, \"seconds\": %.6f, "
           "\"requests_per_s\": %.3f, \"rays_per_s\": %.1f, "
           "\"sent_bytes_per_s\": %.1f, \"received_bytes_per_s\": %.1f, "
           "\"connections\": %d, \"inflight\": %d, \"rays_per_request\": %zu, "
           "\"loop\": \"%s\", \"rate\": %.3f, "
           "\"latency_ms\": {\"min\": %.4f, \"mean\": %.4f, \"stdev\": %.4f, "
           "\"p50\": %.4f, \"p90\": %.4f, \"p99\": %.4f, "
           "\"p999\": %.4f, \"max\": %.4f}, \"histogram_ms\": [",
           n_lat, (unsigned long long)rays, seconds, (double)n_lat / seconds,
           (double)rays / seconds, (double)sent_bytes / seconds,
           (double)received_bytes / seconds, cfg.connections, cfg.inflight,
           cfg.rays, mode, cfg.rate, mn, mean, stdev, p50, p90, p99, p999, mx);
    for (size_t b = 0; b < N_HIST; b++) {
      if (b < N_HIST - 1)
        printf("%s{\"le\": %g, \"count\": %llu}", b ? ", " : "",
               hist_bounds_ms[b], (unsigned long long)hist[b]);
      else
        printf(", {\"le\": \"inf\", \"count\": %llu}",
               (unsigned long long)hist[b]);
    }
    printf("], \"errors\": {");
    int first = 1;
    for (int e = 1; e <= RT_E_COUNT; e++)
      if (errors[e]) {
        printf("%s\"%s\": %llu", first ? "" : ", ",
               e < RT_E_COUNT ? rt_code_name((rt_code_t)e) : "UNKNOWN",
               (unsigned long long)errors[e]);
        first = 0;
      }
    /* The device's busy share: the builds' own times over the run's. */
    printf("}, \"engine_seconds\": %.6f, \"wrong\": %llu}\n", engine_s,
           (unsigned long long)wrong);
  } else {
    printf("requests      %zu answered in %.2f s (%d connections x %d in "
           "flight, %zu rays each, %s loop",
           n_lat, seconds, cfg.connections, cfg.inflight, cfg.rays, mode);
    if (cfg.rate > 0)
      printf(" at %g requests/s", cfg.rate);
    printf(")\n");
    printf("throughput    %.1f requests/s, %.3g rays/s, %.3g MB/s sent, "
           "%.3g MB/s received\n",
           (double)n_lat / seconds, (double)rays / seconds,
           (double)sent_bytes / seconds / 1e6,
           (double)received_bytes / seconds / 1e6);
    printf("latency ms    min %.2f  mean %.2f  stdev %.2f  max %.2f\n", mn,
           mean, stdev, mx);
    printf("              p50 %.2f  p90 %.2f  p99 %.2f  p99.9 %.2f\n", p50,
           p90, p99, p999);
    uint64_t most = 1;
    for (size_t b = 0; b < N_HIST; b++)
      most = hist[b] > most ? hist[b] : most;
    for (size_t b = 0; b < N_HIST; b++) {
      if (hist[b] == 0)
        continue;
      char label[32];
      if (b < N_HIST - 1)
        snprintf(label, sizeof(label), "<= %g", hist_bounds_ms[b]);
      else
        snprintf(label, sizeof(label), "> %g", hist_bounds_ms[b - 1]);
      int bar = (int)(40.0 * (double)hist[b] / (double)most + 0.5);
      printf("  %10s ms %8llu %.*s\n", label, (unsigned long long)hist[b],
             bar > 0 ? bar : 1,
             "########################################");
    }
    printf("errors       ");
    int any = 0;
    for (int e = 1; e <= RT_E_COUNT; e++)
      if (errors[e]) {
        printf(" %s %llu",
               e < RT_E_COUNT ? rt_code_name((rt_code_t)e) : "UNKNOWN",
               (unsigned long long)errors[e]);
        any = 1;
      }
    printf("%s\nwrong         %llu\n", any ? "" : " none",
           (unsigned long long)wrong);
  }
  if (n_lat == 0)
    fprintf(stderr, "raytree-load: no build was answered: is raytreed "
                    "running at %s?\n",
            cfg.socket_path ? cfg.socket_path : "the --tcp address");
  free(lat);
  free(w);
  return wrong || n_lat == 0 ? 1 : 0;
}
