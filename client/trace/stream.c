/* Stream traversal (trace.h, docs/TRACE.md). Each group of G consecutive
 * rays of the order is gathered into a workspace (two 32-byte lines a
 * ray), traced depth first with one list of active rays a stack entry,
 * and its hits scattered back by ray index. The lists are 16-bit local
 * indices, a node's children's written straight into its level's region
 * (stream.h). */
#include "client/trace/stream.h"

#include <immintrin.h>
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>

#define MAX_THREADS 256

void rt_trace_options_default(rt_trace_options_t *opt) {
  memset(opt, 0, sizeof(*opt));
  opt->group_size = 4096;
  opt->threads = 1;
  opt->beam = 0; /* measured: costs more than it culls (docs/TRACE.md) */
  opt->single_max = 4;
  opt->child_order = RT_TRACE_CHILDREN_DIRECTION;
  opt->isa = RT_TRACE_ISA_AUTO;
}

int rt_trace_isa_supported(rt_trace_isa_t isa) {
  switch (isa) {
  case RT_TRACE_ISA_AUTO:
  case RT_TRACE_ISA_SCALAR:
    return 1;
  case RT_TRACE_ISA_AVX2:
#if defined(__x86_64__) || defined(__i386__)
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
    return 0;
#endif
  }
  return 0;
}

const char *rt_trace_isa_name(rt_trace_isa_t isa) {
  static const char *const names[] = {"auto", "scalar", "avx2"};
  return (unsigned)isa < 3 ? names[isa] : "unknown";
}

static const tr_kernels_t *pick_kernels(rt_trace_isa_t isa) {
  if (isa == RT_TRACE_ISA_SCALAR)
    return &tr_kernels_scalar;
  if (rt_trace_isa_supported(RT_TRACE_ISA_AVX2)) {
    tr_kernels_avx2_init();
    return &tr_kernels_avx2;
  }
  return &tr_kernels_scalar;
}

#define LEVEL(w, l) ((size_t)(l)*TR_W * (w)->stride) /* a region's start */

static int ws_init(tr_ws_t *w, uint32_t g) {
  memset(w, 0, sizeof(*w));
  w->nr = aligned_alloc(32, sizeof(tr_nray_t) * g);
  w->lr = aligned_alloc(32, sizeof(tr_lray_t) * g);
  w->hit = malloc(sizeof(rt_trace_hit_t) * g);
  w->id = malloc(sizeof(uint32_t) * g);
  w->stride = g + TR_SLACK;
  w->masks = malloc(g + TR_SLACK);
  w->idx_levels = 16;
  w->idx = malloc(sizeof(uint16_t) * LEVEL(w, w->idx_levels));
  w->stk_cap = 64 * TR_W;
  w->stk = malloc(sizeof(tr_entry_t) * w->stk_cap);
  return w->nr && w->lr && w->hit && w->id && w->masks && w->idx && w->stk;
}

static void ws_free(tr_ws_t *w) {
  free(w->nr), free(w->lr), free(w->hit), free(w->id);
  free(w->idx), free(w->stk), free(w->masks);
  memset(w, 0, sizeof(*w));
}

/* Room for regions 0 .. level and for `entries` stack entries, or 0. */
static int ws_room(tr_ws_t *w, size_t level, size_t entries) {
  if (level >= w->idx_levels) {
    size_t levels = 2 * level;
    uint16_t *p = realloc(w->idx, sizeof(uint16_t) * LEVEL(w, levels));
    if (p == NULL)
      return 0;
    w->idx = p, w->idx_levels = levels;
  }
  if (entries > w->stk_cap) {
    size_t cap = entries * 2;
    tr_entry_t *p = realloc(w->stk, sizeof(tr_entry_t) * cap);
    if (p == NULL)
      return 0;
    w->stk = p, w->stk_cap = cap;
  }
  return 1;
}

/* Ray i into slot k: box-test line, Woop line, an empty hit. A ray with a
 * non-finite or zero direction, or an empty interval, is marked done.
 * The three inverses in one SSE division, a zero or subnormal component
 * first made +-2^-64 (+ for -0) so that its inverse stays finite. Adds
 * the direction (a valid ray), scaled to a dominant component of 1, to
 * sum. */
static void gather_ray(tr_ws_t *w, const rt_trace_rays_t *rays, uint32_t i,
                       uint32_t k, float sum[3]) {
  const float *o = rays->origins + 3 * (size_t)i;
  const float *d = rays->directions + 3 * (size_t)i;
  float tn = rays->tnear ? rays->tnear[i] : 0.0f;
  float tf = rays->tfar ? rays->tfar[i] : INFINITY;
  tr_nray_t *p = &w->nr[k];
  tr_lray_t *q = &w->lr[k];
  const __m128 sign = _mm_set1_ps(-0.0f), tiny = _mm_set1_ps(0x1p-64f);
  __m128 vd = _mm_setr_ps(d[0], d[1], d[2], 1.0f);
  __m128 vo = _mm_setr_ps(o[0], o[1], o[2], 0.0f);
  __m128 small = _mm_cmplt_ps(_mm_andnot_ps(sign, vd), tiny);
  __m128 repl =
      _mm_or_ps(tiny, _mm_and_ps(_mm_cmplt_ps(vd, _mm_setzero_ps()), sign));
  __m128 dd = _mm_or_ps(_mm_and_ps(small, repl), _mm_andnot_ps(small, vd));
  __m128 inv = _mm_div_ps(_mm_set1_ps(1.0f), dd);
  _mm_store_ps(&p->ix, inv);
  _mm_store_ps(&p->oix, _mm_mul_ps(vo, inv));
  p->tn = tn, p->tf = tf;
  float ax = fabsf(d[0]), ay = fabsf(d[1]), az = fabsf(d[2]);
  int kz = ax >= ay ? (ax >= az ? 0 : 2) : (ay >= az ? 1 : 2);
  int kx = kz == 2 ? 0 : kz + 1, ky = kx == 2 ? 0 : kx + 1;
  if (d[kz] < 0) { /* keep the winding, so U, V, W keep their signs */
    int t = kx;
    kx = ky, ky = t;
  }
  float ik = (&p->ix)[kz];
  q->k[0] = (uint8_t)kx, q->k[1] = (uint8_t)ky, q->k[2] = (uint8_t)kz;
  q->k[3] = 0;
  q->sz = ik, q->sx = d[kx] * ik, q->sy = d[ky] * ik;
  q->o[0] = o[0], q->o[1] = o[1], q->o[2] = o[2];
  int ok = d[kz] != 0.0f && ik != 0.0f && fabsf(q->sx) <= 1.0f &&
           fabsf(q->sy) <= 1.0f &&
           fabsf(o[0]) + fabsf(o[1]) + fabsf(o[2]) < INFINITY && tn <= tf;
  if (!ok)
    p->tf = -INFINITY, p->tn = 0.0f;
  if (ok) { /* an invalid ray's d may be NaN: it would spoil the sum */
    float s = fabsf(ik);
    sum[0] += d[0] * s, sum[1] += d[1] * s, sum[2] += d[2] * s;
  }
  w->hit[k] = (rt_trace_hit_t){RT_TRACE_MISS, INFINITY, 0.0f, 0.0f};
  w->id[k] = i;
}

/* Gathers group [begin, begin + n) of the order; sets the group's mean
 * direction, dominant axis and beam. */
static void gather(tr_ws_t *w, const tr_job_t *job, size_t begin, uint32_t n) {
  const rt_trace_rays_t *rays = job->rays;
  const uint32_t *order = job->opt->order;
  float sum[3] = {0, 0, 0};
  uint32_t k0 = job->k->gather8 ? job->k->gather8(rays, order, begin, n, w->nr,
                                                  w->lr, w->hit, w->id, sum)
                                : 0;
  for (uint32_t k = k0; k < n; k++) {
    if (order && k + 48 < n) { /* the rays are scattered: fetch ahead */
      __builtin_prefetch(rays->directions + 3 * (size_t)order[begin + k + 48]);
      __builtin_prefetch(rays->origins + 3 * (size_t)order[begin + k + 48]);
    }
    uint32_t i = order ? order[begin + k] : (uint32_t)(begin + k);
    gather_ray(w, rays, i, k, sum);
  }
  w->n = n;
  float ax = fabsf(sum[0]), ay = fabsf(sum[1]), az = fabsf(sum[2]);
  int k = ax >= ay ? (ax >= az ? 0 : 2) : (ay >= az ? 1 : 2);
  for (int a = 0; a < 3; a++)
    w->dir[a] = sum[a];
  w->axis = job->opt->child_order == RT_TRACE_CHILDREN_AXIS
                ? 2 * k + (sum[k] >= 0)
                : -1;
  w->beam.on = 0;
  if (job->opt->beam)
    tr_beam_make(&w->beam, job->rays, order, begin, n, job->scene);
}

/* Set bits of an 8-bit x (the baseline has no popcnt instruction). */
static inline int pop8(unsigned x) {
  x = x - ((x >> 1) & 0x55u);
  x = (x & 0x33u) + ((x >> 2) & 0x33u);
  return (int)((x + (x >> 4)) & 0x0fu);
}

/* The node's live children front to back along dir: ord[0] nearest.
 * Returns how many. axis >= 0: the node's stored order along that axis
 * direction (0 .. 5). */
static int child_order(const tr_node_t *nd, const float dir[3], unsigned live,
                       int stored, int axis, int ord[TR_W]) {
  int n = 0;
  if (axis >= 0) {
    uint32_t packed = nd->axis_order[axis];
    for (uint32_t i = 0; i < nd->n; i++, packed >>= 3)
      if (live >> (packed & 7) & 1)
        ord[n++] = (int)(packed & 7);
    return n;
  }
  if (stored) {
    for (int j = 0; j < TR_W; j++)
      if (live >> j & 1)
        ord[n++] = j;
    return n;
  }
  /* Keys (box centres along dir, doubled) 4 at a time, then each child's
   * rank: the live children before it, ties in slot order (a stable
   * sort, without the branches of one). */
  __m128 key[2];
  for (int h = 0; h < 2; h++) {
    __m128 k = _mm_mul_ps(_mm_add_ps(_mm_load_ps(nd->lo[0] + 4 * h),
                                     _mm_load_ps(nd->hi[0] + 4 * h)),
                          _mm_set1_ps(dir[0]));
    k = _mm_add_ps(k, _mm_mul_ps(_mm_add_ps(_mm_load_ps(nd->lo[1] + 4 * h),
                                            _mm_load_ps(nd->hi[1] + 4 * h)),
                                 _mm_set1_ps(dir[1])));
    key[h] =
        _mm_add_ps(k, _mm_mul_ps(_mm_add_ps(_mm_load_ps(nd->lo[2] + 4 * h),
                                            _mm_load_ps(nd->hi[2] + 4 * h)),
                                 _mm_set1_ps(dir[2])));
  }
  unsigned nan =
      (unsigned)(_mm_movemask_ps(_mm_cmpunord_ps(key[0], key[0])) |
                 _mm_movemask_ps(_mm_cmpunord_ps(key[1], key[1])) << 4);
  if (nan & live) /* no order among them: as stored */
    return child_order(nd, dir, live, 1, -1, ord);
  float kf[TR_W];
  _mm_storeu_ps(kf, key[0]), _mm_storeu_ps(kf + 4, key[1]);
  for (int j = 0; j < TR_W; j++) {
    if (!(live >> j & 1))
      continue;
    __m128 kj = _mm_set1_ps(kf[j]);
    unsigned lt = (unsigned)(_mm_movemask_ps(_mm_cmplt_ps(key[0], kj)) |
                             _mm_movemask_ps(_mm_cmplt_ps(key[1], kj)) << 4);
    unsigned eq = (unsigned)(_mm_movemask_ps(_mm_cmpeq_ps(key[0], kj)) |
                             _mm_movemask_ps(_mm_cmpeq_ps(key[1], kj)) << 4);
    ord[pop8((lt | (eq & ((1u << j) - 1u))) & live)] = j;
    n++;
  }
  return n;
}

static void prefetch_child(const rt_trace_scene_t *sc, int32_t ref) {
  const char *p = TR_IS_LEAF(ref) ? (const char *)TR_LEAF_AT(sc, ref)
                                  : (const char *)&sc->nodes[ref];
  size_t bytes = TR_IS_LEAF(ref) ? 256 : sizeof(tr_node_t); /* n unread yet */
  for (size_t at = 0; at < bytes; at += 64)
    __builtin_prefetch(p + at);
}

/* One inner node's visit: its children's lists replace its own on the
 * stack, farthest pushed first. Returns 0 when memory runs out. */
static int visit_node(tr_ws_t *w, const tr_job_t *job, tr_entry_t e,
                      size_t *depth) {
  const tr_node_t *nd = &job->scene->nodes[e.ref];
  unsigned live = nd->live;
  if (w->beam.on) {
    unsigned keep = tr_beam_cull(&w->beam, nd) & live;
    w->stats.beam_culls += (uint64_t)pop8(live & ~keep);
    live = keep;
  }
  w->stats.node_visits++;
  if (!live)
    return 1;
  w->stats.box_tests += e.cnt;
  if (!ws_room(w, (size_t)e.level + 1, *depth + TR_W))
    return 0;
  size_t out = LEVEL(w, e.level + 1);
  uint32_t cnt[TR_W];
  job->k->node(nd, w->nr, w->idx + e.off, e.cnt, live, w->masks, w->idx + out,
               w->stride, cnt);
  int ord[TR_W];
  int n = child_order(nd, w->dir, live,
                      job->opt->child_order == RT_TRACE_CHILDREN_STORED,
                      w->axis, ord);
  for (int c = n - 1; c >= 0; c--) { /* farthest pushed first */
    int j = ord[c];
    if (cnt[j] == 0)
      continue;
    w->stk[(*depth)++] =
        (tr_entry_t){nd->child[j], (uint32_t)(out + (size_t)j * w->stride),
                     cnt[j], e.level + 1};
    prefetch_child(job->scene, nd->child[j]); /* BVHs outgrow the caches */
  }
  return 1;
}

/* Traces the gathered group, one stack entry at a time: a leaf tested, a
 * short list sent on one ray at a time, or a node visited (its children
 * pushed and fetched ahead). Returns 0 when memory runs out. */
static int traverse(tr_ws_t *w, const tr_job_t *job) {
  const rt_trace_scene_t *sc = job->scene;
  if (sc->root == TR_EMPTY || w->n == 0)
    return 1;
  for (uint32_t k = 0; k < w->n; k++)
    w->idx[k] = (uint16_t)k;
  size_t depth = 0;
  w->stk[depth++] = (tr_entry_t){sc->root, 0, w->n, 0};
  while (depth > 0) {
    tr_entry_t e = w->stk[--depth];
    if (TR_IS_LEAF(e.ref)) {
      w->stats.leaf_visits++;
      w->stats.triangle_rays += e.cnt;
      job->k->leaf(TR_LEAF_AT(sc, e.ref), w->nr, w->lr, w->idx + e.off, e.cnt,
                   w->hit, job->any);
    } else if (e.cnt <= job->single_max) { /* too few for a stream */
      w->stats.single_rays += e.cnt;
      job->k->single(sc, e.ref, w->nr, w->lr, w->idx + e.off, e.cnt, w->hit,
                     job->any);
    } else if (!visit_node(w, job, e, &depth)) {
      return 0;
    }
  }
  return 1;
}

static void scatter(const tr_ws_t *w, const tr_job_t *job) {
  for (uint32_t k = 0; k < w->n; k++) {
    if (job->occluded)
      job->occluded[w->id[k]] = w->hit[k].prim != RT_TRACE_MISS;
    else
      job->hit[w->id[k]] = w->hit[k];
  }
}

static void stats_add(rt_trace_stats_t *to, const rt_trace_stats_t *s) {
  to->groups += s->groups, to->node_visits += s->node_visits;
  to->box_tests += s->box_tests, to->leaf_visits += s->leaf_visits;
  to->triangle_rays += s->triangle_rays, to->beam_culls += s->beam_culls;
  to->single_rays += s->single_rays;
}

/* The next group of the call gathered into w; 0 when none is left (or
 * the call failed). */
static int take_group(tr_ws_t *w, tr_job_t *job) {
  uint32_t g = job->opt->group_size;
  size_t n_groups = (job->rays->n + g - 1) / g;
  size_t grp = atomic_fetch_add(&job->next, 1);
  if (grp >= n_groups || atomic_load(&job->failed))
    return 0;
  size_t begin = grp * g;
  uint32_t n = (uint32_t)(job->rays->n - begin < g ? job->rays->n - begin : g);
  gather(w, job, begin, n);
  w->stats.groups++;
  return 1;
}

/* A thread: groups taken in turn until none is left. (Interleaving 2 or
 * 4 groups a thread, a node visit of each in turn so that one group's
 * fetches overlap another's tests, measured 0.88-1.0x: the children's
 * prefetches already cover the fetches.) */
static void *worker(void *arg) {
  tr_job_t *job = arg;
  uint32_t g = job->opt->group_size;
  if (job->rays->n < g) /* one short group: workspace for what is there */
    g = (uint32_t)job->rays->n;
  tr_ws_t w;
  memset(&w, 0, sizeof(w));
  int ok = g == 0 || ws_init(&w, g); /* no rays: nothing to take */
  while (ok && take_group(&w, job))
    if ((ok = traverse(&w, job)))
      scatter(&w, job);
  if (!ok)
    atomic_store(&job->failed, 1);
  pthread_mutex_lock(&job->lock);
  stats_add(&job->stats, &w.stats);
  pthread_mutex_unlock(&job->lock);
  ws_free(&w);
  return NULL;
}

static rt_code_t check_call(const rt_trace_scene_t *scene,
                            const rt_trace_rays_t *rays,
                            const rt_trace_options_t *opt, rt_error_t *err) {
  if (scene == NULL || rays == NULL || opt == NULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "scene, rays and options "
                        "must not be NULL");
  if (rays->n > 0 && (rays->origins == NULL || rays->directions == NULL))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "rays need origins and "
                        "directions");
  if (rays->n > 0xffffffffu)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "at most 2^32 - 1 rays a call, got %zu", rays->n);
  if (opt->group_size < 1 || opt->group_size > 65536)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "group_size must be in 1 .. 65536, got %u",
                        opt->group_size);
  if (opt->threads < 1 || opt->threads > MAX_THREADS)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "threads must be in 1 .. %d, got %d", MAX_THREADS,
                        opt->threads);
  if ((unsigned)opt->child_order > RT_TRACE_CHILDREN_STORED)
    return rt_set_error(err, RT_EINVALID_ARGUMENT, "unknown child_order %d",
                        (int)opt->child_order);
  if ((unsigned)opt->isa > RT_TRACE_ISA_AVX2 ||
      !rt_trace_isa_supported(opt->isa))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "isa %s is not supported on this CPU",
                        rt_trace_isa_name(opt->isa));
  return RT_EOK;
}

static rt_code_t run(tr_job_t *job, rt_error_t *err) {
  int threads = job->opt->threads;
  pthread_t tid[MAX_THREADS];
  int started[MAX_THREADS] = {0};
  pthread_mutex_init(&job->lock, NULL);
  for (int j = 1; j < threads; j++)
    started[j] = pthread_create(&tid[j], NULL, worker, job) == 0;
  worker(job); /* a thread that did not start leaves its groups to us */
  for (int j = 1; j < threads; j++)
    if (started[j])
      pthread_join(tid[j], NULL);
  pthread_mutex_destroy(&job->lock);
  if (job->opt->stats)
    *job->opt->stats = job->stats;
  if (atomic_load(&job->failed))
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "no memory for the traversal of groups of %u rays",
                        job->opt->group_size);
  return RT_EOK;
}

static rt_code_t trace(const rt_trace_scene_t *scene,
                       const rt_trace_rays_t *rays,
                       const rt_trace_options_t *opt, rt_trace_hit_t *hit,
                       uint8_t *occluded, rt_error_t *err) {
  rt_clear_error(err);
  rt_code_t rc = check_call(scene, rays, opt, err);
  if (rc != RT_EOK)
    return rc;
  if (hit == NULL && occluded == NULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT, "no array for the hits");
  tr_job_t job;
  memset(&job, 0, sizeof(job));
  job.scene = scene, job.rays = rays, job.opt = opt;
  job.hit = hit, job.occluded = occluded, job.any = occluded != NULL;
  job.k = pick_kernels(opt->isa);
  job.single_max = opt->single_max;
  atomic_init(&job.next, 0);
  atomic_init(&job.failed, 0);
  return run(&job, err);
}

rt_code_t rt_trace_intersect(const rt_trace_scene_t *scene,
                             const rt_trace_rays_t *rays,
                             const rt_trace_options_t *opt, rt_trace_hit_t *hit,
                             rt_error_t *err) {
  return trace(scene, rays, opt, hit, NULL, err);
}

rt_code_t rt_trace_occluded(const rt_trace_scene_t *scene,
                            const rt_trace_rays_t *rays,
                            const rt_trace_options_t *opt, uint8_t *occluded,
                            rt_error_t *err) {
  return trace(scene, rays, opt, NULL, occluded, err);
}
