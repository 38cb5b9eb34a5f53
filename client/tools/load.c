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

#include "client/rays/rays.h"
#include "client/tools/check.h"
#include "client/tools/flags.h"
#include "proto/util.h"
#include "raytree/client.h"

/* Upper bounds (ms) of the latency histogram's buckets; one more bucket
 * holds the rest. */
static const double hist_bounds_ms[] = {0.1, 0.2, 0.5, 1,    2,    5,
                                        10,  20,  50,  100,  200,  500,
                                        1e3, 2e3, 5e3, 10e3, 30e3, 60e3};
#define N_HIST (sizeof(hist_bounds_ms) / sizeof(*hist_bounds_ms) + 1)

typedef struct {
  rt_flags_conn_t conn; /* --socket, --tcp, --timeout */
  int connections, inflight, json;
  int shm; /* --shm: rays and answers through a shared-memory region */
  size_t rays;
  int dist;
  rt_options_t opt;
  double duration; /* seconds, when > 0 */
  long requests;   /* total, when > 0 */
  double rate;     /* open loop: requests/s over all connections, when > 0 */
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

/* Bytes of a tree's arrays, as they came in the data section. */
static uint64_t tree_bytes(const rt_tree_t *t) {
  uint64_t b = 0;
#define XX(field, type, dtype, n, per, want)                                   \
  if (t->field)                                                                \
    b += (uint64_t)sizeof(type) * (per)*t->n;
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  return b;
}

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
  rt_client_t *c = rt_flags_connect(&cfg->conn, err);
  rt_client_region_free(NULL, sr->region, err); /* the last connection's */
  sr->region = NULL;
  if (c != NULL && cfg->shm && shm_setup(c, cfg, r, sr, err) != RT_EOK) {
    rt_client_close(c);
    c = NULL;
  }
  return c;
}

/* One connection's loop state: the builds in flight, oldest first
 * (answers come in request order), with their send times (scheduled
 * times, open loop). */
typedef struct {
  rt_client_t *c;
  rt_rays_t rays;
  shm_rays_t sr;
  rt_batch_t b;
  double period, next_send; /* open loop: this connection's share */
  double *sent;
  int head, in_flight, broken;
} flight_t;

static void count_error(worker_t *w, rt_code_t code, uint64_t n) {
  w->errors[code < RT_E_COUNT ? code : RT_E_COUNT] += n;
}

/* Open loop, not due yet: waits for the send time, or returns 1 when an
 * answer comes first or nothing is left to send (-1: look again). */
static int wait_due(const load_cfg_t *cfg, flight_t *f) {
  double left = f->next_send - rt_now_s();
  struct pollfd pfd = {rt_client_fd(f->c), POLLIN, 0};
  if (f->in_flight > 0 &&
      poll(&pfd, 1, left < 1 ? (int)(left * 1e3) + 1 : 1000) > 0)
    return 1;
  if (f->in_flight == 0)
    sleep_until(cfg, f->next_send);
  if (!take_request_pending(cfg))
    return 1;
  return rt_now_s() < f->next_send ? -1 : 0;
}

/* Sends builds until --inflight are in flight, none is due (open loop) or
 * none is left; a failed send marks the connection broken. */
static void send_due(worker_t *w, flight_t *f) {
  const load_cfg_t *cfg = w->cfg;
  rt_error_t err;
  while (!f->broken && f->in_flight < cfg->inflight) {
    if (f->period > 0 && rt_now_s() < f->next_send) {
      int r = wait_due(cfg, f);
      if (r > 0)
        break;
      if (r < 0)
        continue;
    }
    if (!take_request(cfg))
      break;
    double t_send = rt_now_s(); /* latency counts the upload too */
    int slot = (f->head + f->in_flight) % cfg->inflight;
    if (send_one(f->c, cfg, &f->b, &f->sr, slot, &err) != RT_EOK) {
      count_error(w, err.code, 1);
      f->broken = 1;
      break;
    }
    w->bytes_sent += 24 + (cfg->shm ? 0 : 24 * (uint64_t)cfg->rays);
    f->sent[slot] = f->period > 0 ? f->next_send : t_send;
    f->in_flight++;
    f->next_send += f->period;
  }
}

/* Records a good answer t after ms, checking it. */
static void record_answer(worker_t *w, rt_tree_t *t, double ms) {
  const load_cfg_t *cfg = w->cfg;
  char msg[256];
  record_latency(w, ms);
  w->rays += t->n_rays;
  w->bytes_received += 24 + (cfg->shm ? 0 : tree_bytes(t));
  w->engine_s += t->timings.total;
  if (rt_check_answer(t, cfg->rays, msg, sizeof(msg)) ||
      (cfg->opt.leaf_order == RT_LEAF_ORDER_INDEX &&
       rt_check_index_order(t, msg, sizeof(msg)))) {
    if (w->wrong++ == 0)
      snprintf(w->first_wrong, sizeof(w->first_wrong), "%s", msg);
  }
  if (!cfg->shm) /* a shared-memory answer is a view of the region */
    rt_tree_free(t);
}

/* The connection is gone, and the builds in flight on it with it (counted
 * as rc). Builds are idempotent: reconnect (behind a load balancer, to a
 * live daemon) and go on while there is work left. 0, or -1 when no
 * connection could be made. */
static int reconnect(worker_t *w, flight_t *f, rt_code_t rc) {
  rt_error_t err;
  count_error(w, rc, (uint64_t)f->in_flight);
  atomic_fetch_add(&answered, f->in_flight);
  f->in_flight = 0;
  f->head = 0;
  f->broken = 0;
  rt_client_close(f->c);
  f->c = NULL;
  for (int tries = 0; tries < 50 && f->c == NULL && !atomic_load(&stop_sending);
       tries++)
    if ((f->c = connect_worker(w->cfg, &f->rays, &f->sr, &err)) == NULL)
      usleep(100000);
  return f->c ? 0 : -1;
}

/* Takes the oldest build's answer; -1 when the connection is gone and
 * could not be made again. */
static int take_answer(worker_t *w, flight_t *f) {
  rt_error_t err;
  rt_tree_t t;
  rt_code_t rc = rt_client_recv_build(f->c, NULL, &t, &err);
  double ms = (rt_now_s() - f->sent[f->head]) * 1e3;
  f->head = (f->head + 1) % w->cfg->inflight;
  f->in_flight--;
  atomic_fetch_add(&answered, 1);
  if (rc == RT_EOK) {
    record_answer(w, &t, ms);
    return 0;
  }
  count_error(w, rc, 1);
  if (!w->first_error[0])
    snprintf(w->first_error, sizeof(w->first_error), "%s: %s", rt_code_name(rc),
             err.msg);
  if (rc == RT_EIO || rc == RT_EPROTOCOL || f->broken)
    return reconnect(w, f, rc);
  return 0;
}

static void *worker_main(void *arg) {
  worker_t *w = arg;
  const load_cfg_t *cfg = w->cfg;
  rt_error_t err;
  flight_t f = {0};
  if (rt_rays_alloc(&f.rays, cfg->rays) < 0)
    return NULL;
  rt_rays_generate(&f.rays, (rt_dist_t)cfg->dist, 1000 + (uint64_t)w->index);
  if ((f.c = connect_worker(cfg, &f.rays, &f.sr, &err)) == NULL) {
    count_error(w, err.code, 1);
    fprintf(stderr, "raytree-load: connection %d: %s: %s\n", w->index,
            rt_code_name(err.code), err.msg);
    rt_rays_free(&f.rays);
    return NULL;
  }
  f.b = rt_rays_batch(&f.rays);
  /* Open loop: sends spread evenly over the connections' phases. */
  f.period = cfg->rate > 0 ? cfg->connections / cfg->rate : 0;
  f.next_send = t_start + f.period * w->index / cfg->connections;
  f.sent = calloc((size_t)cfg->inflight, sizeof(double));
  for (;;) {
    send_due(w, &f);
    if (f.in_flight == 0 && (f.broken || !take_request_pending(cfg)))
      break;
    if (f.in_flight > 0 && take_answer(w, &f) < 0)
      break;
  }
  free(f.sent);
  rt_rays_free(&f.rays);
  rt_client_close(f.c);
  rt_client_region_free(NULL, f.sr.region, &err); /* unmapped with c */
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

/* The flags into cfg: RT_FLAGS_RUN, or the exit status. */
static int parse_flags(load_cfg_t *cfg, int argc, char **argv) {
  static const char *dists[RT_DIST_COUNT + 1];
  static const char *const orders[] = {"key", "index", NULL};
  for (int d = 0; d < RT_DIST_COUNT; d++)
    dists[d] = rt_dist_name((rt_dist_t)d);
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(&cfg->conn),
      RT_FLAG_TCP(&cfg->conn),
      RT_FLAG_UINT("--connections", cfg->connections, 1, 4096, "N",
                   "connections, one thread each"),
      RT_FLAG_UINT("--inflight", cfg->inflight, 1, 1024, "M",
                   "builds in flight on each"),
      RT_FLAG_UINT("--rays", cfg->rays, 1, 1u << 30, "N", "rays a build"),
      RT_FLAG_CHOICE("--distribution", cfg->dist, dists, "NAME",
                     "the rays (pixels: the camera's in pixel order)"),
      RT_FLAG_UINT("--leaf-size", cfg->opt.leaf_size, 1, RT_MAX_LEAF_SIZE, "N",
                   "build option: split leaves with more rays"),
      RT_FLAG_UINT("--max-depth", cfg->opt.max_depth, 0, RT_MAX_DEPTH, "D",
                   "build option: the deepest level"),
      RT_FLAG_CHOICE("--leaf-order", cfg->opt.leaf_order, orders, "key|index",
                     "rays inside a leaf by key or by index"),
      RT_FLAG_SECONDS("--duration", cfg->duration, 1e-3, 86400,
                      "run this long (10 s unless --requests is given)"),
      RT_FLAG_UINT("--requests", cfg->requests, 1, 1ull << 40, "N",
                   "or send this many builds in all"),
      /* Below one build in 1,000 s a run is a hang, not a load. */
      RT_FLAG_REAL("--rate", cfg->rate, 1e-3, 1e6, "R",
                   "open loop: R requests/s over all connections, latency "
                   "from each request's scheduled send (default: closed "
                   "loop)"),
      RT_FLAG_TIMEOUT(&cfg->conn, "of connecting and of each answer"),
      RT_FLAG_SWITCH("--shm", cfg->shm,
                     "rays and answers through a shared-memory region per "
                     "connection (Unix socket only): no array on the socket"),
      RT_FLAG_SWITCH("--json", cfg->json, "one JSON object instead of text"),
  };
  const rt_flags_spec_t spec = {
      "raytree-load",
      "Keeps builds in flight on several connections, checks every answer "
      "and reports\nrequests/s, rays/s, bytes/s, latency and errors.",
      "Exits 1 when an answer was wrong or nothing was answered, 2 on bad "
      "flags.",
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  int rc = rt_flags_parse(&spec, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  if ((rc = rt_flags_check_shm(&spec, cfg->shm, &cfg->conn)) != RT_FLAGS_RUN)
    return rc;
  if (cfg->duration > 0 && cfg->requests > 0)
    return rt_flags_fail(&spec, "give --duration or --requests, not both");
  if (cfg->duration <= 0 && cfg->requests <= 0)
    cfg->duration = 10;
  return RT_FLAGS_RUN;
}

/* Runs one thread a connection, with a progress line once a second on
 * stderr; returns the run's seconds, until its last thread finished. */
static double run_workers(const load_cfg_t *cfg, worker_t *w) {
  t_start = rt_now_s();
  for (int i = 0; i < cfg->connections; i++) {
    w[i].cfg = cfg;
    w[i].index = i;
    pthread_create(&w[i].thread, NULL, worker_main, &w[i]);
  }
  double last = t_start;
  for (int done = 0; !done;) {
    usleep(100000);
    done = 1;
    for (int i = 0; i < cfg->connections; i++) {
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
  }
  fprintf(stderr, "\n");
  /* Not until the loop above noticed, up to 0.1 s later. */
  double t_last = t_start;
  for (int i = 0; i < cfg->connections; i++)
    t_last = w[i].t_end > t_last ? w[i].t_end : t_last;
  return t_last > t_start ? t_last - t_start : rt_now_s() - t_start;
}

/* The run over all connections. */
typedef struct {
  double seconds, engine_s;
  uint64_t rays, wrong, errors[RT_E_COUNT + 1];
  uint64_t sent_bytes, received_bytes;
  double *lat; /* sorted */
  size_t n_lat;
  uint64_t hist[N_HIST];
  double mean, stdev, p50, p90, p99, p999, min, max;
} summary_t;

/* Sums the workers' counts into s, saying each connection's first wrong
 * answer and first error on stderr. */
static void sum_workers(const load_cfg_t *cfg, const worker_t *w,
                        summary_t *s) {
  for (int i = 0; i < cfg->connections; i++) {
    s->engine_s += w[i].engine_s;
    s->n_lat += w[i].n_lat;
    s->rays += w[i].rays;
    s->wrong += w[i].wrong;
    s->sent_bytes += w[i].bytes_sent;
    s->received_bytes += w[i].bytes_received;
    for (int e = 0; e <= RT_E_COUNT; e++)
      s->errors[e] += w[i].errors[e];
    if (w[i].wrong)
      fprintf(stderr,
              "raytree-load: connection %d: %llu wrong answers, the "
              "first: %s\n",
              i, (unsigned long long)w[i].wrong, w[i].first_wrong);
    if (w[i].first_error[0])
      fprintf(stderr, "raytree-load: connection %d: the first error: %s\n", i,
              w[i].first_error);
  }
}

/* Every latency in one sorted array (freeing the workers'), its histogram,
 * mean, stdev and percentiles. */
static void latency_stats(const load_cfg_t *cfg, worker_t *w, summary_t *s) {
  size_t n = s->n_lat, k = 0;
  s->lat = malloc((n ? n : 1) * sizeof(double));
  for (int i = 0; i < cfg->connections; i++) {
    if (w[i].n_lat > 0) /* lat_ms is NULL on a connection with none */
      memcpy(s->lat + k, w[i].lat_ms, w[i].n_lat * sizeof(double));
    k += w[i].n_lat;
    free(w[i].lat_ms);
  }
  double *lat = s->lat, sum = 0, sum2 = 0;
  qsort(lat, n, sizeof(double), cmp_double);
  for (size_t i = 0; i < n; i++) {
    sum += lat[i];
    size_t b = 0;
    while (b < N_HIST - 1 && lat[i] > hist_bounds_ms[b])
      b++;
    s->hist[b]++;
  }
  s->mean = n ? sum / (double)n : 0;
  for (size_t i = 0; i < n; i++)
    sum2 += (lat[i] - s->mean) * (lat[i] - s->mean);
  s->stdev = n > 1 ? sqrt(sum2 / (double)(n - 1)) : 0;
  s->p50 = percentile(lat, n, 50), s->p90 = percentile(lat, n, 90);
  s->p99 = percentile(lat, n, 99), s->p999 = percentile(lat, n, 99.9);
  s->min = n ? lat[0] : 0, s->max = n ? lat[n - 1] : 0;
}

static const char *error_name(int e) {
  return e < RT_E_COUNT ? rt_code_name((rt_code_t)e) : "UNKNOWN";
}

static void print_json(const load_cfg_t *cfg, const summary_t *s) {
  double sec = s->seconds;
  printf("{\"requests\": %zu, \"rays\": %llu, \"seconds\": %.6f, "
         "\"requests_per_s\": %.3f, \"rays_per_s\": %.1f, "
         "\"sent_bytes_per_s\": %.1f, \"received_bytes_per_s\": %.1f, "
         "\"connections\": %d, \"inflight\": %d, \"rays_per_request\": %zu, "
         "\"loop\": \"%s\", \"rate\": %.3f, "
         "\"latency_ms\": {\"min\": %.4f, \"mean\": %.4f, \"stdev\": %.4f, "
         "\"p50\": %.4f, \"p90\": %.4f, \"p99\": %.4f, "
         "\"p999\": %.4f, \"max\": %.4f}, \"histogram_ms\": [",
         s->n_lat, (unsigned long long)s->rays, sec, (double)s->n_lat / sec,
         (double)s->rays / sec, (double)s->sent_bytes / sec,
         (double)s->received_bytes / sec, cfg->connections, cfg->inflight,
         cfg->rays, cfg->rate > 0 ? "open" : "closed", cfg->rate, s->min,
         s->mean, s->stdev, s->p50, s->p90, s->p99, s->p999, s->max);
  for (size_t b = 0; b < N_HIST; b++) {
    if (b < N_HIST - 1)
      printf("%s{\"le\": %g, \"count\": %llu}", b ? ", " : "",
             hist_bounds_ms[b], (unsigned long long)s->hist[b]);
    else
      printf(", {\"le\": \"inf\", \"count\": %llu}",
             (unsigned long long)s->hist[b]);
  }
  printf("], \"errors\": {");
  int first = 1;
  for (int e = 1; e <= RT_E_COUNT; e++)
    if (s->errors[e]) {
      printf("%s\"%s\": %llu", first ? "" : ", ", error_name(e),
             (unsigned long long)s->errors[e]);
      first = 0;
    }
  /* The device's busy share: the builds' own times over the run's. */
  printf("}, \"engine_seconds\": %.6f, \"wrong\": %llu}\n", s->engine_s,
         (unsigned long long)s->wrong);
}

/* The latency histogram as bars, the fullest bucket 40 wide. */
static void print_histogram(const summary_t *s) {
  uint64_t most = 1;
  for (size_t b = 0; b < N_HIST; b++)
    most = s->hist[b] > most ? s->hist[b] : most;
  for (size_t b = 0; b < N_HIST; b++) {
    if (s->hist[b] == 0)
      continue;
    char label[32];
    if (b < N_HIST - 1)
      snprintf(label, sizeof(label), "<= %g", hist_bounds_ms[b]);
    else
      snprintf(label, sizeof(label), "> %g", hist_bounds_ms[b - 1]);
    int bar = (int)(40.0 * (double)s->hist[b] / (double)most + 0.5);
    printf("  %10s ms %8llu %.*s\n", label, (unsigned long long)s->hist[b],
           bar > 0 ? bar : 1, "########################################");
  }
}

static void print_text(const load_cfg_t *cfg, const summary_t *s) {
  double sec = s->seconds;
  printf("requests      %zu answered in %.2f s (%d connections x %d in "
         "flight, %zu rays each, %s loop",
         s->n_lat, sec, cfg->connections, cfg->inflight, cfg->rays,
         cfg->rate > 0 ? "open" : "closed");
  if (cfg->rate > 0)
    printf(" at %g requests/s", cfg->rate);
  printf(")\n");
  printf("throughput    %.1f requests/s, %.3g rays/s, %.3g MB/s sent, "
         "%.3g MB/s received\n",
         (double)s->n_lat / sec, (double)s->rays / sec,
         (double)s->sent_bytes / sec / 1e6,
         (double)s->received_bytes / sec / 1e6);
  printf("latency ms    min %.2f  mean %.2f  stdev %.2f  max %.2f\n", s->min,
         s->mean, s->stdev, s->max);
  printf("              p50 %.2f  p90 %.2f  p99 %.2f  p99.9 %.2f\n", s->p50,
         s->p90, s->p99, s->p999);
  print_histogram(s);
  printf("errors       ");
  int any = 0;
  for (int e = 1; e <= RT_E_COUNT; e++)
    if (s->errors[e]) {
      printf(" %s %llu", error_name(e), (unsigned long long)s->errors[e]);
      any = 1;
    }
  printf("%s\nwrong         %llu\n", any ? "" : " none",
         (unsigned long long)s->wrong);
}

int main(int argc, char **argv) {
  load_cfg_t cfg = {.conn = RT_FLAGS_CONN_DEFAULT,
                    .connections = 8,
                    .inflight = 4,
                    .rays = 262144,
                    .dist = RT_DIST_UNIFORM};
  rt_options_default(&cfg.opt);
  int rc = parse_flags(&cfg, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  atomic_store(&requests_left, cfg.requests);
  worker_t *w = calloc((size_t)cfg.connections, sizeof(*w));
  summary_t s = {0};
  s.seconds = run_workers(&cfg, w);
  sum_workers(&cfg, w, &s);
  latency_stats(&cfg, w, &s);
  if (cfg.json)
    print_json(&cfg, &s);
  else
    print_text(&cfg, &s);
  if (s.n_lat == 0) {
    char where[300];
    fprintf(stderr,
            "raytree-load: no build was answered: is raytreed "
            "running at %s?\n",
            rt_flags_where(&cfg.conn, where, sizeof(where)));
  }
  free(s.lat);
  free(w);
  return s.wrong || s.n_lat == 0 ? 1 : 0;
}
