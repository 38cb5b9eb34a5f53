/* The AVX2 kernels (kernels.h). A node: for a long list 8 rays at a time
 * in the lanes against each child box, for a short one a ray at a time
 * against the 8 child boxes in the lanes; survivors appended to every
 * child's list without a branch. A leaf: one ray against 8 triangles. A
 * group's gather: 8 rays at a time. Compiled for the baseline with
 * per-function targets; picked at run time (stream.c). */
#include "client/trace/kernels.h"

#include <immintrin.h>
#include <math.h>
#include <pthread.h>
#include <string.h>

#define AVX2 __attribute__((target("avx2,fma")))
/* the inner steps, inlined into each kernel whatever its size */
#define AVX2_INLINE AVX2 __attribute__((always_inline)) static inline

/* pack[m]: the pshufb control that moves the uint16 lanes set in m to the
 * front (a left-pack), for the children's lists. */
static uint8_t pack[256][16];
static pthread_once_t pack_once = PTHREAD_ONCE_INIT;

static void pack_init(void) {
  for (int m = 0; m < 256; m++) {
    int at = 0;
    memset(pack[m], 0x80, 16);
    for (int j = 0; j < 8; j++)
      if (m >> j & 1)
        pack[m][2 * at] = (uint8_t)(2 * j),
                    pack[m][2 * at + 1] = (uint8_t)(2 * j + 1), at++;
  }
}

void tr_kernels_avx2_init(void) {
  pthread_once(&pack_once, pack_init);
}

/* hi widened by |hi| 2^-20 (kernels.h) */
AVX2_INLINE __m256 widen(__m256 hi) {
  return _mm256_fmadd_ps(_mm256_andnot_ps(_mm256_set1_ps(-0.0f), hi),
                         _mm256_set1_ps(TR_BOX_EPS), hi);
}

/* Ray p against the 8 boxes whose planes nearer and farther along each
 * axis (for p's octant: the signs of its inverse direction) are n* and
 * f*: its 8-bit hit mask, and its entry distances. These planes are the
 * ones min and max would pick, so the distances are the same floats. */
AVX2_INLINE unsigned box8(const tr_nray_t *p, __m256 nx, __m256 ny, __m256 nz,
                          __m256 fx, __m256 fy, __m256 fz, __m256 *entry) {
  __m256 ix = _mm256_broadcast_ss(&p->ix), oix = _mm256_broadcast_ss(&p->oix);
  __m256 iy = _mm256_broadcast_ss(&p->iy), oiy = _mm256_broadcast_ss(&p->oiy);
  __m256 iz = _mm256_broadcast_ss(&p->iz), oiz = _mm256_broadcast_ss(&p->oiz);
  __m256 lo = _mm256_max_ps(
      _mm256_max_ps(_mm256_fmsub_ps(nx, ix, oix), _mm256_fmsub_ps(ny, iy, oiy)),
      _mm256_max_ps(_mm256_fmsub_ps(nz, iz, oiz), _mm256_broadcast_ss(&p->tn)));
  __m256 hi = _mm256_min_ps(
      _mm256_min_ps(_mm256_fmsub_ps(fx, ix, oix), _mm256_fmsub_ps(fy, iy, oiy)),
      _mm256_min_ps(_mm256_fmsub_ps(fz, iz, oiz), _mm256_broadcast_ss(&p->tf)));
  *entry = lo;
  return (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(lo, widen(hi), _CMP_LE_OQ));
}

/* Pass 1: each ray against the 8 boxes, its 8-bit hit mask to masks[k]. */
AVX2 static void node_masks(const tr_node_t *nd, const tr_nray_t *r,
                            const uint16_t *act, uint32_t m, unsigned live,
                            uint8_t *masks) {
  const __m256 lox = _mm256_load_ps(nd->lo[0]), hix = _mm256_load_ps(nd->hi[0]);
  const __m256 loy = _mm256_load_ps(nd->lo[1]), hiy = _mm256_load_ps(nd->hi[1]);
  const __m256 loz = _mm256_load_ps(nd->lo[2]), hiz = _mm256_load_ps(nd->hi[2]);
  for (uint32_t k = 0; k < m; k++) {
    const tr_nray_t *p = r + act[k];
    __m256 ix = _mm256_broadcast_ss(&p->ix), oix = _mm256_broadcast_ss(&p->oix);
    __m256 iy = _mm256_broadcast_ss(&p->iy), oiy = _mm256_broadcast_ss(&p->oiy);
    __m256 iz = _mm256_broadcast_ss(&p->iz), oiz = _mm256_broadcast_ss(&p->oiz);
    __m256 x0 = _mm256_fmsub_ps(lox, ix, oix),
           x1 = _mm256_fmsub_ps(hix, ix, oix);
    __m256 y0 = _mm256_fmsub_ps(loy, iy, oiy),
           y1 = _mm256_fmsub_ps(hiy, iy, oiy);
    __m256 z0 = _mm256_fmsub_ps(loz, iz, oiz),
           z1 = _mm256_fmsub_ps(hiz, iz, oiz);
    __m256 lo = _mm256_max_ps(
        _mm256_max_ps(_mm256_min_ps(x0, x1), _mm256_min_ps(y0, y1)),
        _mm256_max_ps(_mm256_min_ps(z0, z1), _mm256_broadcast_ss(&p->tn)));
    __m256 hi = _mm256_min_ps(
        _mm256_min_ps(_mm256_max_ps(x0, x1), _mm256_max_ps(y0, y1)),
        _mm256_min_ps(_mm256_max_ps(z0, z1), _mm256_broadcast_ss(&p->tf)));
    masks[k] = (uint8_t)((unsigned)_mm256_movemask_ps(
                             _mm256_cmp_ps(lo, widen(hi), _CMP_LE_OQ)) &
                         live);
  }
  memset(masks + m, 0, 8); /* pass 2 reads 8 at a time */
}

/* Pass 2: child j's list, 8 rays a step: their mask bytes' bit j picks
 * which of the 8 indices a left-pack keeps. Stores may run 7 past the
 * list (the stride leaves room); act may be read 7 past m. */
AVX2 static uint32_t node_list(const uint16_t *act, uint32_t m,
                               const uint8_t *masks, int j, uint16_t *out) {
  const __m128i bit = _mm_set1_epi8((char)(1 << j));
  uint32_t c = 0;
  for (uint32_t k = 0; k < m; k += 8) {
    __m128i mb = _mm_loadl_epi64((const __m128i *)(masks + k));
    unsigned sel = (unsigned)_mm_movemask_epi8(
                       _mm_cmpeq_epi8(_mm_and_si128(mb, bit), bit)) &
                   0xffu;
    __m128i ids = _mm_loadu_si128((const __m128i *)(act + k));
    ids = _mm_shuffle_epi8(ids, _mm_loadu_si128((const __m128i *)pack[sel]));
    _mm_storeu_si128((__m128i *)(out + c), ids);
    c += (uint32_t)__builtin_popcount(sel);
  }
  return c;
}

/* A node, 8 rays a step in the 8 lanes: the step's rays' 32-byte lines
 * transposed into one register a field, then each live child's box tested
 * against all 8 and the survivors' indices left-packed onto its list. The
 * arithmetic of each (ray, box) pair is the single-ray one (the same FMA,
 * min and max), so the lists are the same as a box at a time would give.
 * Stores may run 7 past a list (the stride leaves room); act may be read
 * 7 past m. */
typedef struct {
  __m256 ix, iy, iz, tn, oix, oiy, oiz, tf;
} rays8_t;

AVX2_INLINE rays8_t rays8_load(const tr_nray_t *r, const uint16_t *id) {
  /* rows i and i + 4 share a register: their low halves, then their high */
  __m256 lo[4], hi[4];
#pragma GCC unroll 4
  for (int i = 0; i < 4; i++) {
    const float *a = &r[id[i]].ix, *b = &r[id[i + 4]].ix;
    lo[i] = _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_load_ps(a)),
                                 _mm_load_ps(b), 1);
    hi[i] = _mm256_insertf128_ps(_mm256_castps128_ps256(_mm_load_ps(a + 4)),
                                 _mm_load_ps(b + 4), 1);
  }
  rays8_t q;
  __m256 t0 = _mm256_unpacklo_ps(lo[0], lo[1]),
         t1 = _mm256_unpackhi_ps(lo[0], lo[1]);
  __m256 t2 = _mm256_unpacklo_ps(lo[2], lo[3]),
         t3 = _mm256_unpackhi_ps(lo[2], lo[3]);
  q.ix = _mm256_shuffle_ps(t0, t2, 0x44),
  q.iy = _mm256_shuffle_ps(t0, t2, 0xee);
  q.iz = _mm256_shuffle_ps(t1, t3, 0x44),
  q.tn = _mm256_shuffle_ps(t1, t3, 0xee);
  t0 = _mm256_unpacklo_ps(hi[0], hi[1]), t1 = _mm256_unpackhi_ps(hi[0], hi[1]);
  t2 = _mm256_unpacklo_ps(hi[2], hi[3]), t3 = _mm256_unpackhi_ps(hi[2], hi[3]);
  q.oix = _mm256_shuffle_ps(t0, t2, 0x44),
  q.oiy = _mm256_shuffle_ps(t0, t2, 0xee);
  q.oiz = _mm256_shuffle_ps(t1, t3, 0x44),
  q.tf = _mm256_shuffle_ps(t1, t3, 0xee);
  return q;
}

/* Which of the 8 rays enter child j's box within their [tn, tf]. */
AVX2_INLINE unsigned rays8_box(const rays8_t *q, const tr_node_t *nd, int j) {
  __m256 x0 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->lo[0][j]), q->ix, q->oix);
  __m256 x1 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->hi[0][j]), q->ix, q->oix);
  __m256 y0 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->lo[1][j]), q->iy, q->oiy);
  __m256 y1 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->hi[1][j]), q->iy, q->oiy);
  __m256 z0 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->lo[2][j]), q->iz, q->oiz);
  __m256 z1 =
      _mm256_fmsub_ps(_mm256_broadcast_ss(&nd->hi[2][j]), q->iz, q->oiz);
  __m256 lo =
      _mm256_max_ps(_mm256_max_ps(_mm256_min_ps(x0, x1), _mm256_min_ps(y0, y1)),
                    _mm256_max_ps(_mm256_min_ps(z0, z1), q->tn));
  __m256 hi =
      _mm256_min_ps(_mm256_min_ps(_mm256_max_ps(x0, x1), _mm256_max_ps(y0, y1)),
                    _mm256_min_ps(_mm256_max_ps(z0, z1), q->tf));
  return (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(lo, widen(hi), _CMP_LE_OQ));
}

/* The same for 8 rays of one octant, whose nearer planes along each axis
 * are near[a] (lo or hi) and farther ones far[a]: no min or max needed to
 * order a slab's two distances, and the same floats come out (the FMA is
 * monotonic in the plane for a fixed sign of the inverse direction). */
AVX2_INLINE unsigned rays8_box_octant(const rays8_t *q,
                                      const float *const near[3],
                                      const float *const far[3], int j) {
  __m256 x0 = _mm256_fmsub_ps(_mm256_broadcast_ss(near[0] + j), q->ix, q->oix);
  __m256 y0 = _mm256_fmsub_ps(_mm256_broadcast_ss(near[1] + j), q->iy, q->oiy);
  __m256 z0 = _mm256_fmsub_ps(_mm256_broadcast_ss(near[2] + j), q->iz, q->oiz);
  __m256 x1 = _mm256_fmsub_ps(_mm256_broadcast_ss(far[0] + j), q->ix, q->oix);
  __m256 y1 = _mm256_fmsub_ps(_mm256_broadcast_ss(far[1] + j), q->iy, q->oiy);
  __m256 z1 = _mm256_fmsub_ps(_mm256_broadcast_ss(far[2] + j), q->iz, q->oiz);
  __m256 lo = _mm256_max_ps(_mm256_max_ps(x0, y0), _mm256_max_ps(z0, q->tn));
  __m256 hi = _mm256_min_ps(_mm256_min_ps(x1, y1), _mm256_min_ps(z1, q->tf));
  return (unsigned)_mm256_movemask_ps(_mm256_cmp_ps(lo, widen(hi), _CMP_LE_OQ));
}

/* Appends the rays of ids that hit (a bit a lane) to *list. */
AVX2_INLINE void rays8_append(uint16_t **list, __m128i ids, unsigned hit) {
  _mm_storeu_si128(
      (__m128i *)*list,
      _mm_shuffle_epi8(ids, _mm_loadu_si128((const __m128i *)pack[hit])));
  *list += __builtin_popcount(hit);
}

/* Lists shorter than this go a ray at a time (node_masks, node_list):
 * the 8-ray steps of a short list are mostly empty lanes. */
#define RAYS8_MIN 16

AVX2 static void node_avx2(const tr_node_t *nd, const tr_nray_t *r,
                           const uint16_t *act, uint32_t m, unsigned live,
                           uint8_t *masks, uint16_t *out, uint32_t stride,
                           uint32_t cnt[TR_W]) {
  if (m < RAYS8_MIN) {
    node_masks(nd, r, act, m, live, masks);
    for (int j = 0; j < TR_W; j++)
      cnt[j] = live >> j & 1
                   ? node_list(act, m, masks, j, out + (size_t)j * stride)
                   : 0;
    return;
  }
  uint16_t *list[TR_W]; /* where each child's list goes on */
  for (int j = 0; j < TR_W; j++)
    list[j] = out + (size_t)j * stride;
  for (uint32_t k = 0; k < m; k += 8) {
    const uint16_t *id = act + k;
    uint16_t tail[8];
    unsigned valid = 0xffu;
    if (m - k < 8) { /* the last rays: pad with the first, masked out */
      valid = (1u << (m - k)) - 1u;
      for (uint32_t i = 0; i < 8; i++)
        tail[i] = i < m - k ? id[i] : id[0];
      id = tail;
    }
    rays8_t q = rays8_load(r, id);
    __m128i ids = _mm_loadu_si128((const __m128i *)id);
    /* the signs of the inverse directions: one octant for all 8 (padding
     * lanes repeat a ray) is the common case for a coherent group */
    unsigned sx = (unsigned)_mm256_movemask_ps(q.ix);
    unsigned sy = (unsigned)_mm256_movemask_ps(q.iy);
    unsigned sz = (unsigned)_mm256_movemask_ps(q.iz);
    if ((sx == 0 || sx == 0xffu) && (sy == 0 || sy == 0xffu) &&
        (sz == 0 || sz == 0xffu)) {
      const float *const near[3] = {sx ? nd->hi[0] : nd->lo[0],
                                    sy ? nd->hi[1] : nd->lo[1],
                                    sz ? nd->hi[2] : nd->lo[2]};
      const float *const far[3] = {sx ? nd->lo[0] : nd->hi[0],
                                   sy ? nd->lo[1] : nd->hi[1],
                                   sz ? nd->lo[2] : nd->hi[2]};
#pragma GCC unroll 8
      for (int j = 0; j < TR_W; j++)
        if (live >> j & 1)
          rays8_append(&list[j], ids,
                       rays8_box_octant(&q, near, far, j) & valid);
    } else {
#pragma GCC unroll 8
      for (int j = 0; j < TR_W; j++)
        if (live >> j & 1)
          rays8_append(&list[j], ids, rays8_box(&q, nd, j) & valid);
    }
  }
  for (int j = 0; j < TR_W; j++)
    cnt[j] = (uint32_t)(list[j] - (out + (size_t)j * stride));
}

/* 8 x 8 floats: rows r[0 .. 8) into columns c[0 .. 8). */
AVX2_INLINE void transpose8(const __m256 r[8], __m256 c[8]) {
  __m256 t[8], u[8];
  for (int i = 0; i < 8; i += 2) {
    t[i] = _mm256_unpacklo_ps(r[i], r[i + 1]);
    t[i + 1] = _mm256_unpackhi_ps(r[i], r[i + 1]);
  }
  for (int i = 0; i < 8; i += 4) {
    u[i] = _mm256_shuffle_ps(t[i], t[i + 2], 0x44);
    u[i + 1] = _mm256_shuffle_ps(t[i], t[i + 2], 0xee);
    u[i + 2] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0x44);
    u[i + 3] = _mm256_shuffle_ps(t[i + 1], t[i + 3], 0xee);
  }
  for (int i = 0; i < 4; i++) {
    c[i] = _mm256_permute2f128_ps(u[i], u[i + 4], 0x20);
    c[i + 4] = _mm256_permute2f128_ps(u[i], u[i + 4], 0x31);
  }
}

/* Lanes whose edge functions came out zero, again in double. */
static void edges_fix(unsigned zero, const float *ax, const float *ay,
                      const float *bx, const float *by, const float *cx,
                      const float *cy, float *u, float *v, float *w) {
  for (int j = 0; j < TR_W; j++)
    if (zero >> j & 1)
      tr_edges_double(ax[j], ay[j], bx[j], by[j], cx[j], cy[j], &u[j], &v[j],
                      &w[j]);
}

/* The sheared, translated vertices of the leaf's triangles for ray q.
 * v[j]: vertex j's coordinate arrays, coordinate a at v[j] + a * n (the
 * leaf's, found once for all its rays). */
typedef struct {
  __m256 ax, ay, az, bx, by, bz, cx, cy, cz;
} woop_t;

AVX2_INLINE woop_t woop_vertices(const float *const v[3], uint32_t n,
                                 const tr_lray_t *q) {
  int kx = q->k[0], ky = q->k[1], kz = q->k[2];
  size_t ox = (size_t)kx * n, oy = (size_t)ky * n, oz = (size_t)kz * n;
  __m256 px = _mm256_broadcast_ss(&q->o[kx]),
         py = _mm256_broadcast_ss(&q->o[ky]);
  __m256 pz = _mm256_broadcast_ss(&q->o[kz]);
  __m256 sx = _mm256_broadcast_ss(&q->sx), sy = _mm256_broadcast_ss(&q->sy);
  woop_t w;
  w.az = _mm256_sub_ps(_mm256_loadu_ps(v[0] + oz), pz);
  w.bz = _mm256_sub_ps(_mm256_loadu_ps(v[1] + oz), pz);
  w.cz = _mm256_sub_ps(_mm256_loadu_ps(v[2] + oz), pz);
  /* the same mul-then-sub as the scalar kernel, so the same hits */
  w.ax = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[0] + ox), px),
                       _mm256_mul_ps(sx, w.az));
  w.ay = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[0] + oy), py),
                       _mm256_mul_ps(sy, w.az));
  w.bx = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[1] + ox), px),
                       _mm256_mul_ps(sx, w.bz));
  w.by = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[1] + oy), py),
                       _mm256_mul_ps(sy, w.bz));
  w.cx = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[2] + ox), px),
                       _mm256_mul_ps(sx, w.cz));
  w.cy = _mm256_sub_ps(_mm256_sub_ps(_mm256_loadu_ps(v[2] + oy), py),
                       _mm256_mul_ps(sy, w.cz));
  return w;
}

/* Edge functions U, V, W of 8 triangles; zero lanes redone in double. */
AVX2_INLINE void woop_edges(const woop_t *w, unsigned lanes, __m256 *u,
                            __m256 *v, __m256 *e) {
  *u = _mm256_sub_ps(_mm256_mul_ps(w->cx, w->by), _mm256_mul_ps(w->cy, w->bx));
  *v = _mm256_sub_ps(_mm256_mul_ps(w->ax, w->cy), _mm256_mul_ps(w->ay, w->cx));
  *e = _mm256_sub_ps(_mm256_mul_ps(w->bx, w->ay), _mm256_mul_ps(w->by, w->ax));
  const __m256 z = _mm256_setzero_ps();
  __m256 any0 = _mm256_or_ps(_mm256_or_ps(_mm256_cmp_ps(*u, z, _CMP_EQ_OQ),
                                          _mm256_cmp_ps(*v, z, _CMP_EQ_OQ)),
                             _mm256_cmp_ps(*e, z, _CMP_EQ_OQ));
  unsigned zero = (unsigned)_mm256_movemask_ps(any0) & lanes;
  if (zero) {
    float ax[8], ay[8], bx[8], by[8], cx[8], cy[8], U[8], V[8], W[8];
    _mm256_storeu_ps(ax, w->ax), _mm256_storeu_ps(ay, w->ay);
    _mm256_storeu_ps(bx, w->bx), _mm256_storeu_ps(by, w->by);
    _mm256_storeu_ps(cx, w->cx), _mm256_storeu_ps(cy, w->cy);
    _mm256_storeu_ps(U, *u), _mm256_storeu_ps(V, *v), _mm256_storeu_ps(W, *e);
    edges_fix(zero, ax, ay, bx, by, cx, cy, U, V, W);
    *u = _mm256_loadu_ps(U), *v = _mm256_loadu_ps(V), *e = _mm256_loadu_ps(W);
  }
}

/* A leaf, one ray at a time against its triangles in the lanes. (8 rays
 * in the lanes against one triangle at a time, for 8 rays of one Woop
 * permutation as a tree group's are, measured no faster: 1.0x for camera
 * rays, 0.85-1.02x for photons, with leaves of 5 triangles on average then.) */
AVX2 static void leaf_avx2(const tr_leaf_t *lf, tr_nray_t *r,
                           const tr_lray_t *l, const uint16_t *act, uint32_t m,
                           rt_trace_hit_t *hit, int any) {
  const unsigned lanes = (1u << lf->n) - 1u;
  const __m256 z = _mm256_setzero_ps();
  const float *const vert[3] = {tr_leaf_coord(lf, 0, 0),
                                tr_leaf_coord(lf, 1, 0),
                                tr_leaf_coord(lf, 2, 0)};
  for (uint32_t k = 0; k < m; k++) {
    uint32_t a = act[k];
    tr_nray_t *p = r + a;
    const tr_lray_t *q = l + a;
    if (!(p->tf >= p->tn))
      continue;
    woop_t w = woop_vertices(vert, lf->n, q);
    __m256 u, v, e;
    woop_edges(&w, lanes, &u, &v, &e);
    __m256 neg = _mm256_or_ps(_mm256_or_ps(_mm256_cmp_ps(u, z, _CMP_LT_OQ),
                                           _mm256_cmp_ps(v, z, _CMP_LT_OQ)),
                              _mm256_cmp_ps(e, z, _CMP_LT_OQ));
    __m256 pos = _mm256_or_ps(_mm256_or_ps(_mm256_cmp_ps(u, z, _CMP_GT_OQ),
                                           _mm256_cmp_ps(v, z, _CMP_GT_OQ)),
                              _mm256_cmp_ps(e, z, _CMP_GT_OQ));
    __m256 outside = _mm256_and_ps(neg, pos); /* edges of both signs */
    if (((unsigned)_mm256_movemask_ps(outside) & lanes) == lanes)
      continue; /* no triangle in reach: no t to compute */
    __m256 det = _mm256_add_ps(_mm256_add_ps(u, v), e);
    __m256 sz = _mm256_broadcast_ss(&q->sz);
    __m256 tt =
        _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(u, _mm256_mul_ps(sz, w.az)),
                                    _mm256_mul_ps(v, _mm256_mul_ps(sz, w.bz))),
                      _mm256_mul_ps(e, _mm256_mul_ps(sz, w.cz)));
    __m256 t = _mm256_div_ps(tt, det);
    __m256 ok = _mm256_andnot_ps(outside, _mm256_cmp_ps(det, z, _CMP_NEQ_OQ));
    ok = _mm256_and_ps(
        ok, _mm256_cmp_ps(t, _mm256_broadcast_ss(&p->tn), _CMP_GT_OQ));
    ok = _mm256_and_ps(
        ok, _mm256_cmp_ps(t, _mm256_broadcast_ss(&p->tf), _CMP_LT_OQ));
    unsigned hits = (unsigned)_mm256_movemask_ps(ok) & lanes;
    if (!hits)
      continue;
    float ts[8];
    _mm256_storeu_ps(ts, t);
    int best = __builtin_ctz(hits);
    for (unsigned h = hits & (hits - 1); h && !any; h &= h - 1)
      if (ts[__builtin_ctz(h)] < ts[best])
        best = __builtin_ctz(h);
    float us[8], vs[8], ds[8];
    _mm256_storeu_ps(us, v), _mm256_storeu_ps(vs, e), _mm256_storeu_ps(ds, det);
    hit[a] = (rt_trace_hit_t){lf->prim[best], ts[best], us[best] / ds[best],
                              vs[best] / ds[best]};
    p->tf = any ? -INFINITY : ts[best];
  }
}

/* One step of ray a's own traversal, the classic way: pop its top; test a
 * leaf, or the node's 8 boxes and push the children it enters, nearest
 * last (on top) by its own entry distance, prefetching that one. */
AVX2_INLINE void single_step(const rt_trace_scene_t *sc, tr_nray_t *r,
                             const tr_lray_t *l, uint16_t a,
                             rt_trace_hit_t *hit, int any, int32_t *stack,
                             int *depth) {
  const tr_nray_t *p = r + a;
  int32_t ref = stack[--*depth];
  if (TR_IS_LEAF(ref)) {
    leaf_avx2(TR_LEAF_AT(sc, ref), r, l, &a, 1, hit, any);
    return;
  }
  const tr_node_t *nd = &sc->nodes[ref];
  /* the planes nearer along each axis for this ray's octant */
  int sx = p->ix < 0, sy = p->iy < 0, sz = p->iz < 0;
  __m256 entry;
  unsigned m = box8(p, _mm256_load_ps(sx ? nd->hi[0] : nd->lo[0]),
                    _mm256_load_ps(sy ? nd->hi[1] : nd->lo[1]),
                    _mm256_load_ps(sz ? nd->hi[2] : nd->lo[2]),
                    _mm256_load_ps(sx ? nd->lo[0] : nd->hi[0]),
                    _mm256_load_ps(sy ? nd->lo[1] : nd->hi[1]),
                    _mm256_load_ps(sz ? nd->lo[2] : nd->hi[2]), &entry) &
               nd->live;
  float dist[8], key[8];
  _mm256_storeu_ps(dist, entry);
  int base = *depth;
  for (; m; m &= m - 1) { /* far first on the stack: insertion by dist */
    int j = __builtin_ctz(m), at = (*depth)++ - base;
    while (at > 0 && key[at - 1] < dist[j])
      key[at] = key[at - 1], stack[base + at] = stack[base + at - 1], at--;
    key[at] = dist[j], stack[base + at] = nd->child[j];
  }
  if (*depth > base) { /* the next for this ray, after the others' steps */
    int32_t next = stack[*depth - 1];
    const char *q = TR_IS_LEAF(next) ? (const char *)TR_LEAF_AT(sc, next)
                                     : (const char *)&sc->nodes[next];
    for (int line = 0; line < 4; line++)
      _mm_prefetch(q + 64 * line, _MM_HINT_T0);
  }
}

/* The rays act[0 .. m) each through the subtree at ref on its own, up to
 * TR_SINGLES of them in lockstep, one step each in turn, so that their
 * cache misses overlap. For the few rays a stream leaves at a node,
 * where list upkeep would cost more than it saves. */
#define TR_SINGLES 4
AVX2 static void single_avx2(const rt_trace_scene_t *sc, int32_t ref,
                             tr_nray_t *r, const tr_lray_t *l,
                             const uint16_t *act, uint32_t m,
                             rt_trace_hit_t *hit, int any) {
  int32_t stack[TR_SINGLES][TR_STACK];
  int depth[TR_SINGLES];
  for (uint32_t b = 0; b < m; b += TR_SINGLES) {
    uint32_t n = m - b < TR_SINGLES ? m - b : TR_SINGLES;
    for (uint32_t i = 0; i < n; i++)
      stack[i][0] = ref, depth[i] = 1;
    for (int busy = 1; busy;) {
      busy = 0;
      for (uint32_t i = 0; i < n; i++) {
        const tr_nray_t *p = r + act[b + i];
        if (depth[i] == 0 || !(p->tf >= p->tn)) {
          depth[i] = 0;
          continue;
        }
        single_step(sc, r, l, act[b + i], hit, any, stack[i], &depth[i]);
        busy |= depth[i] > 0;
      }
    }
  }
}

/* a where m is set, else b */
AVX2_INLINE __m256 pick(__m256 m, __m256 a, __m256 b) {
  return _mm256_blendv_ps(b, a, m);
}

/* 8 rays of a group as read from the batch: origins, directions, their
 * inverses (a zero or subnormal component made +-2^-64 first, as
 * gather_ray does), tnear and tfar; i their indices. */
typedef struct {
  __m256i i;
  __m256 o[3], d[3], inv[3], tn, tf;
} rays8_in_t;

/* The x, y and z of 8 rays' 3-float vectors at v + 3 at[j], one register
 * each: a 16-byte load a ray (the 4th float is the next ray's, unused),
 * two rays a register, transposed in its halves. Cheaper than AVX2 gathers
 * of the three components (6 a block), which AMD's cores run slowly. */
AVX2_INLINE void xyz8_load(const float *v, const uint32_t at[8],
                           __m256 xyz[3]) {
  __m256 r[4];
#pragma GCC unroll 4
  for (int j = 0; j < 4; j++)
    r[j] = _mm256_insertf128_ps(
        _mm256_castps128_ps256(_mm_loadu_ps(v + 3 * (size_t)at[j])),
        _mm_loadu_ps(v + 3 * (size_t)at[j + 4]), 1);
  __m256 t0 = _mm256_unpacklo_ps(r[0], r[1]),
         t1 = _mm256_unpackhi_ps(r[0], r[1]);
  __m256 t2 = _mm256_unpacklo_ps(r[2], r[3]),
         t3 = _mm256_unpackhi_ps(r[2], r[3]);
  xyz[0] = _mm256_shuffle_ps(t0, t2, 0x44);
  xyz[1] = _mm256_shuffle_ps(t0, t2, 0xee);
  xyz[2] = _mm256_shuffle_ps(t1, t3, 0x44);
}

AVX2_INLINE rays8_in_t gather8_load(const rt_trace_rays_t *rays,
                                    const uint32_t *order, size_t begin,
                                    uint32_t k, uint32_t n) {
  const __m256 sign = _mm256_set1_ps(-0.0f), tiny = _mm256_set1_ps(0x1p-64f);
  const __m256 zero = _mm256_setzero_ps();
  if (order && k + 56 < n) /* the rays are scattered: fetch ahead */
    for (int j = 48; j < 56; j++) {
      size_t at = 3 * (size_t)order[begin + k + j];
      _mm_prefetch((const char *)(rays->directions + at), _MM_HINT_T0);
      _mm_prefetch((const char *)(rays->origins + at), _MM_HINT_T0);
    }
  rays8_in_t q;
  q.i = order ? _mm256_loadu_si256((const __m256i *)(order + begin + k))
              : _mm256_add_epi32(_mm256_set1_epi32((int)(begin + k)),
                                 _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  /* a 16-byte load of the last ray's 12 would read past the arrays */
  __m256i last = _mm256_set1_epi32((int)(rays->n - 1));
  if (_mm256_movemask_epi8(_mm256_cmpeq_epi32(q.i, last)) == 0) {
    uint32_t at[8];
    _mm256_storeu_si256((__m256i *)at, q.i);
    xyz8_load(rays->origins, at, q.o);
    xyz8_load(rays->directions, at, q.d);
  } else {
    __m256i i3 = _mm256_add_epi32(q.i, _mm256_add_epi32(q.i, q.i));
    for (int a = 0; a < 3; a++) {
      __m256i at = _mm256_add_epi32(i3, _mm256_set1_epi32(a));
      q.o[a] = _mm256_i32gather_ps(rays->origins, at, 4);
      q.d[a] = _mm256_i32gather_ps(rays->directions, at, 4);
    }
  }
  for (int a = 0; a < 3; a++) {
    __m256 small =
        _mm256_cmp_ps(_mm256_andnot_ps(sign, q.d[a]), tiny, _CMP_LT_OQ);
    __m256 repl = _mm256_or_ps(
        tiny, _mm256_and_ps(_mm256_cmp_ps(q.d[a], zero, _CMP_LT_OQ), sign));
    q.inv[a] = _mm256_div_ps(_mm256_set1_ps(1.0f), pick(small, repl, q.d[a]));
  }
  q.tn = rays->tnear ? _mm256_i32gather_ps(rays->tnear, q.i, 4) : zero;
  q.tf = rays->tfar ? _mm256_i32gather_ps(rays->tfar, q.i, 4)
                    : _mm256_set1_ps(INFINITY);
  return q;
}

/* Woop's axes of 8 rays, as gather_ray picks them: kz the dominant axis,
 * (kx, ky) = (1, 2), (2, 0), (0, 1) for kz = 0, 1, 2, swapped when
 * d[kz] < 0; the shear, 1 / d[kz], the axes packed as the line's k bytes,
 * and which rays are valid. */
typedef struct {
  __m256 sx, sy, ik, ok;
  __m256i kb;
} woop8_t;

AVX2_INLINE __m256 pick3i(__m256 k0, __m256 k1, int a, int b, int c) {
  return pick(k0, _mm256_castsi256_ps(_mm256_set1_epi32(a)),
              pick(k1, _mm256_castsi256_ps(_mm256_set1_epi32(b)),
                   _mm256_castsi256_ps(_mm256_set1_epi32(c))));
}

AVX2_INLINE woop8_t woop8_axes(const rays8_in_t *q) {
  const __m256 sign = _mm256_set1_ps(-0.0f), zero = _mm256_setzero_ps();
  const __m256 one = _mm256_set1_ps(1.0f);
  __m256 ax = _mm256_andnot_ps(sign, q->d[0]);
  __m256 ay = _mm256_andnot_ps(sign, q->d[1]);
  __m256 az = _mm256_andnot_ps(sign, q->d[2]);
  /* kz = ax >= ay ? (ax >= az ? 0 : 2) : (ay >= az ? 1 : 2) */
  __m256 xy = _mm256_cmp_ps(ax, ay, _CMP_GE_OQ);
  __m256 k0 = _mm256_and_ps(xy, _mm256_cmp_ps(ax, az, _CMP_GE_OQ));
  __m256 k1 = _mm256_andnot_ps(xy, _mm256_cmp_ps(ay, az, _CMP_GE_OQ));
  __m256 dk = pick(k0, q->d[0], pick(k1, q->d[1], q->d[2]));
  __m256 dx = pick(k0, q->d[1], pick(k1, q->d[2], q->d[0]));
  __m256 dy = pick(k0, q->d[2], pick(k1, q->d[0], q->d[1]));
  __m256 kx = pick3i(k0, k1, 1, 2, 0), ky = pick3i(k0, k1, 2, 0, 1);
  __m256 kz = pick3i(k0, k1, 0, 1, 2);
  __m256 swap = _mm256_cmp_ps(dk, zero, _CMP_LT_OQ);
  woop8_t w;
  w.ik = pick(k0, q->inv[0], pick(k1, q->inv[1], q->inv[2]));
  w.sx = _mm256_mul_ps(pick(swap, dy, dx), w.ik);
  w.sy = _mm256_mul_ps(pick(swap, dx, dy), w.ik);
  w.kb = _mm256_or_si256(
      _mm256_or_si256(
          _mm256_castps_si256(pick(swap, ky, kx)),
          _mm256_slli_epi32(_mm256_castps_si256(pick(swap, kx, ky)), 8)),
      _mm256_slli_epi32(_mm256_castps_si256(kz), 16));
  __m256 osum = _mm256_add_ps(_mm256_add_ps(_mm256_andnot_ps(sign, q->o[0]),
                                            _mm256_andnot_ps(sign, q->o[1])),
                              _mm256_andnot_ps(sign, q->o[2]));
  w.ok = _mm256_and_ps(_mm256_cmp_ps(dk, zero, _CMP_NEQ_UQ),
                       _mm256_cmp_ps(w.ik, zero, _CMP_NEQ_UQ));
  w.ok = _mm256_and_ps(
      w.ok, _mm256_cmp_ps(_mm256_andnot_ps(sign, w.sx), one, _CMP_LE_OQ));
  w.ok = _mm256_and_ps(
      w.ok, _mm256_cmp_ps(_mm256_andnot_ps(sign, w.sy), one, _CMP_LE_OQ));
  w.ok = _mm256_and_ps(
      w.ok, _mm256_cmp_ps(osum, _mm256_set1_ps(INFINITY), _CMP_LT_OQ));
  w.ok = _mm256_and_ps(w.ok, _mm256_cmp_ps(q->tn, q->tf, _CMP_LE_OQ));
  return w;
}

/* gather_ray (stream.c) for 8 rays at once, the same arithmetic lane by
 * lane: the same floats and flags come out (but for the bits of a NaN). */
AVX2 static uint32_t gather8_avx2(const rt_trace_rays_t *rays,
                                  const uint32_t *order, size_t begin,
                                  uint32_t n, tr_nray_t *nr, tr_lray_t *lr,
                                  rt_trace_hit_t *hit, uint32_t *id,
                                  float sum[3]) {
  if (rays->n > 0x2aaaaaaau) /* 3 i + 2 must fit the gathers' int32 */
    return 0;
  const __m256 sign = _mm256_set1_ps(-0.0f);
  uint32_t done = n / 8 * 8;
  for (uint32_t k = 0; k < done; k += 8) {
    rays8_in_t q = gather8_load(rays, order, begin, k, n);
    woop8_t w = woop8_axes(&q);
    __m256 rows[8], cols[8];
    rows[0] = q.inv[0], rows[1] = q.inv[1], rows[2] = q.inv[2];
    rows[3] = _mm256_and_ps(w.ok, q.tn); /* an invalid ray: [0, -inf] */
    for (int a = 0; a < 3; a++)
      rows[4 + a] = _mm256_mul_ps(q.o[a], q.inv[a]);
    rows[7] = pick(w.ok, q.tf, _mm256_set1_ps(-INFINITY));
    transpose8(rows, cols);
    for (int j = 0; j < 8; j++)
      _mm256_store_ps(&nr[k + j].ix, cols[j]);
    rows[0] = q.o[0], rows[1] = q.o[1], rows[2] = q.o[2], rows[3] = w.sx;
    rows[4] = w.sy, rows[5] = w.ik, rows[6] = _mm256_castsi256_ps(w.kb);
    rows[7] = _mm256_setzero_ps();
    transpose8(rows, cols);
    for (int j = 0; j < 8; j++)
      _mm256_store_ps(lr[k + j].o, cols[j]);
    /* the group's direction sum, ray by ray as gather_ray adds it */
    float x[8], y[8], z[8];
    __m256 sc = _mm256_andnot_ps(sign, w.ik); /* invalid rays add nothing */
    _mm256_storeu_ps(x, _mm256_and_ps(w.ok, _mm256_mul_ps(q.d[0], sc)));
    _mm256_storeu_ps(y, _mm256_and_ps(w.ok, _mm256_mul_ps(q.d[1], sc)));
    _mm256_storeu_ps(z, _mm256_and_ps(w.ok, _mm256_mul_ps(q.d[2], sc)));
    for (int j = 0; j < 8; j++)
      sum[0] += x[j], sum[1] += y[j], sum[2] += z[j];
    _mm256_storeu_si256((__m256i *)(id + k), q.i);
    for (int j = 0; j < 8; j++)
      hit[k + j] = (rt_trace_hit_t){RT_TRACE_MISS, INFINITY, 0.0f, 0.0f};
  }
  return done;
}

const tr_kernels_t tr_kernels_avx2 = {node_avx2, leaf_avx2, gather8_avx2,
                                      single_avx2};
