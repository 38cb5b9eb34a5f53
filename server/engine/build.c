/* The device pipeline that builds one tree (docs/ALGORITHM.md, "The device
 * path"): classify, reduce root bounds, exact keys, a radix sort of only the
 * key bits the tree needs, the tree level by level (refining by more key
 * bits only the nodes that must split further), a final sort inside each
 * leaf, and node bounds when asked for. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "contract.h"
#include "device.h"
#include "util.h"

/* Widest radix digit of one sort pass; more bits mean fewer passes but a
 * histogram that spills out of L1 on a CPU. */
#define RT_SORT_PASS_BITS 8
/* Segments up to this many pairs are sorted whole by one work-item while
 * they sit in cache (rt_sort_local); longer ones by blocked radix passes
 * over the device. The first, global sort goes deep enough to bring the
 * segments of an even batch below RT_LOCAL_TARGET. */
#define RT_LOCAL_MAX 65536
#define RT_LOCAL_TARGET 32768
/* The local sort radix-sorts this many levels past those the tree needs:
 * the perm orders rays inside leaves by full key anyway, and a radix pass
 * in cache is cheaper than insertion-sorting the runs it leaves (1M
 * uniform rays: local sort 10 -> 5.5 ms). */
#define RT_LOCAL_EXTRA_LEVELS 2

struct rt_engine {
  rt_device_t dev;
  float *bnd;                  /* host copy of the boundary table */
  size_t bnd_cap;              /* floats */
  uint32_t *scratch;           /* block and segment descriptors, slots */
  size_t scratch_cap;          /* uint32s */
  int profile;                 /* $RAYTREE_PROFILE: time every kernel apart */
  double kernel_s[RT_K_COUNT]; /* with profile: seconds per kernel, past
                                  its first call (which compiles it) */
  double first_s[RT_K_COUNT];  /* the first call's seconds */
  uint32_t kernel_calls[RT_K_COUNT];
};

/* Growable node arrays, the host's half of the tree. */
typedef struct {
  uint32_t n, cap;
  uint32_t *first, *count, *child_first;
  uint8_t *child_count, *level, *sorted_to;
  uint64_t *cell;
} nodes_t;

#define ARG(k, i, v)                                                           \
  do {                                                                         \
    if (st == CL_SUCCESS)                                                      \
      st = clSetKernelArg(e->dev.kernel[k], (i), sizeof(v), &(v));             \
  } while (0)
#define BUF(id) (e->dev.buf[RT_BUF_##id])
#define CHECK(call)                                                            \
  do {                                                                         \
    if (st != CL_SUCCESS) {                                                    \
      rc = rt_cl_fail(err, call, st);                                          \
      goto error;                                                              \
    }                                                                          \
  } while (0)
#define TRY(expr)                                                              \
  do {                                                                         \
    if ((rc = (expr)) != RT_EOK)                                               \
      goto error;                                                              \
  } while (0)

/* Enqueues kernel k over `items` work-items (rounded up to the fixed
 * work-group size; the kernels ignore the excess). */
static rt_code_t launch(rt_engine_t *e, rt_kernel_id_t k, size_t items,
                        rt_error_t *err) {
  if (items == 0)
    return RT_EOK;
  size_t local = e->dev.local_size;
  size_t global = (items + local - 1) / local * local;
  double t0 = e->profile ? (clFinish(e->dev.queue), rt_now_s()) : 0;
  cl_int st = clEnqueueNDRangeKernel(e->dev.queue, e->dev.kernel[k], 1, NULL,
                                     &global, &local, 0, NULL, NULL);
  if (st != CL_SUCCESS)
    return rt_cl_fail(err, "clEnqueueNDRangeKernel", st);
  if (e->profile) {
    clFinish(e->dev.queue);
    if (e->kernel_calls[k]++ == 0)
      e->first_s[k] = rt_now_s() - t0;
    else
      e->kernel_s[k] += rt_now_s() - t0;
  }
  return RT_EOK;
}

static rt_code_t upload(rt_engine_t *e, rt_buffer_id_t id, const void *src,
                        size_t bytes, rt_error_t *err) {
  rt_code_t rc = rt_device_reserve(&e->dev, id, bytes, err);
  if (rc != RT_EOK || bytes == 0)
    return rc;
  cl_int st = clEnqueueWriteBuffer(e->dev.queue, e->dev.buf[id], CL_TRUE, 0,
                                   bytes, src, 0, NULL, NULL);
  return st == CL_SUCCESS ? RT_EOK
                          : rt_cl_fail(err, "clEnqueueWriteBuffer", st);
}

/* Puts n rays' worth of one input array where the kernels read it. A CPU
 * device reads the caller's memory in place (CL_MEM_USE_HOST_PTR), which
 * saves copying 24 bytes a ray; a GPU gets a copy in its resident buffer.
 * The kernels only read the input, and the build finishes before it
 * returns, so the borrowed memory is never written or kept. */
static rt_code_t stage_input(rt_engine_t *e, rt_buffer_id_t id,
                             const float *src, uint32_t n, rt_error_t *err) {
  if (e->dev.is_gpu || n == 0)
    return upload(e, id, src, 12 * (size_t)n, err);
  if (e->dev.buf[id])
    clReleaseMemObject(e->dev.buf[id]);
  cl_int st;
  e->dev.buf[id] =
      clCreateBuffer(e->dev.context, CL_MEM_READ_ONLY | CL_MEM_USE_HOST_PTR,
                     12 * (size_t)n, (void *)src, &st);
  e->dev.buf_size[id] = 0; /* never reused: the next build wraps anew */
  if (st != CL_SUCCESS) {
    e->dev.buf[id] = NULL;
    return rt_cl_fail(err, "clCreateBuffer (input)", st);
  }
  return RT_EOK;
}

static rt_code_t download(rt_engine_t *e, rt_buffer_id_t id, size_t offset,
                          void *dst, size_t bytes, rt_error_t *err) {
  if (bytes == 0)
    return RT_EOK;
  cl_int st = clEnqueueReadBuffer(e->dev.queue, e->dev.buf[id], CL_TRUE, offset,
                                  bytes, dst, 0, NULL, NULL);
  return st == CL_SUCCESS ? RT_EOK : rt_cl_fail(err, "clEnqueueReadBuffer", st);
}

static rt_code_t finish(rt_engine_t *e, rt_error_t *err) {
  cl_int st = clFinish(e->dev.queue);
  return st == CL_SUCCESS ? RT_EOK : rt_cl_fail(err, "clFinish", st);
}

static uint32_t *scratch(rt_engine_t *e, size_t n, rt_error_t *err) {
  if (n > e->scratch_cap) {
    uint32_t *p = realloc(e->scratch, n * sizeof(uint32_t));
    if (p == NULL) {
      rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for scratch");
      return NULL;
    }
    e->scratch = p;
    e->scratch_cap = n;
  }
  return e->scratch;
}

/* How many work-items take a batch of n rays, one contiguous chunk each. */
static uint32_t ray_items(const rt_engine_t *e, uint32_t n) {
  uint32_t per = e->dev.is_gpu ? 64 : 2048;
  uint32_t most = e->dev.is_gpu ? 1u << 16 : 16 * e->dev.compute_units;
  uint32_t items = (n + per - 1) / per;
  if (items > most)
    items = most;
  if (items == 0)
    items = 1;
  /* Whole work-groups: every launched item owns a slot of the per-item
   * partials, and the surplus ones get an empty chunk. */
  uint32_t local = (uint32_t)e->dev.local_size;
  return (items + local - 1) / local * local;
}

/* Spreads n independent small tasks (segments, parents, leaves) over the
 * device: on a CPU a few work-items, each a contiguous chunk of tasks, since
 * every work-group costs PoCL a dispatch; on a GPU one task a work-item.
 * Returns the work-items and sets *chunk. */
static uint32_t task_items(const rt_engine_t *e, uint32_t n, cl_uint *chunk) {
  uint32_t items = e->dev.is_gpu ? n : 16 * e->dev.compute_units;
  if (items > n)
    items = n;
  if (items == 0)
    items = 1;
  *chunk = (n + items - 1) / items;
  return items;
}

/* Sorts each segment [begin[s], begin[s] + count[s]) of the device's
 * (keys, vals) stably by key bits [lo_bit, hi_bit). `whole` says the
 * segments cover the whole array, so the ping-pong buffers can swap roles
 * instead of copying sorted segments back. */
static rt_code_t sort_segments(rt_engine_t *e, const uint32_t *begin,
                               const uint32_t *count, uint32_t n_segs,
                               unsigned lo_bit, unsigned hi_bit, int whole,
                               rt_error_t *err) {
  rt_code_t rc = RT_EOK;
  cl_int st = CL_SUCCESS;
  if (hi_bit <= lo_bit || n_segs == 0)
    return RT_EOK;
  uint64_t total = 0;
  for (uint32_t s = 0; s < n_segs; s++)
    total += count[s];
  /* A block per work-item: big enough to amortize a histogram, small
   * enough to keep every compute unit busy. */
  uint64_t bs = e->dev.is_gpu ? 1024 : total / (8 * e->dev.compute_units) + 1;
  if (bs < 4096)
    bs = 4096;
  uint32_t n_blocks = 0;
  for (uint32_t s = 0; s < n_segs; s++)
    n_blocks += (uint32_t)((count[s] + bs - 1) / bs);
  uint32_t *sc = scratch(e, 2 * (size_t)n_blocks + 2 * (size_t)n_segs, err);
  if (sc == NULL)
    return RT_EOUT_OF_MEMORY;
  uint32_t *bb = sc, *be = sc + n_blocks, *sbf = be + n_blocks,
           *sbc = sbf + n_segs, nb = 0;
  for (uint32_t s = 0; s < n_segs; s++) {
    sbf[s] = nb;
    for (uint64_t off = 0; off < count[s]; off += bs, nb++) {
      bb[nb] = begin[s] + (uint32_t)off;
      be[nb] = begin[s] + (uint32_t)(off + bs < count[s] ? off + bs : count[s]);
    }
    sbc[s] = nb - sbf[s];
  }
  TRY(upload(e, RT_BUF_block_begin, bb, 4 * (size_t)n_blocks, err));
  TRY(upload(e, RT_BUF_block_end, be, 4 * (size_t)n_blocks, err));
  TRY(upload(e, RT_BUF_seg_begin, begin, 4 * (size_t)n_segs, err));
  TRY(upload(e, RT_BUF_seg_block_first, sbf, 4 * (size_t)n_segs, err));
  TRY(upload(e, RT_BUF_seg_block_count, sbc, 4 * (size_t)n_segs, err));

  unsigned bits_total = hi_bit - lo_bit;
  unsigned passes = (bits_total + RT_SORT_PASS_BITS - 1) / RT_SORT_PASS_BITS;
  unsigned per_pass = (bits_total + passes - 1) / passes;
  TRY(rt_device_reserve(&e->dev, RT_BUF_hist, 4 * (size_t)n_blocks << per_pass,
                        err));
  for (unsigned shift = lo_bit; shift < hi_bit; shift += per_pass) {
    cl_uint sh = shift,
            bits = hi_bit - shift < per_pass ? hi_bit - shift : per_pass;
    cl_uint nbk = n_blocks, ns = n_segs;
    ARG(RT_K_rt_sort_histogram, 0, BUF(keys));
    ARG(RT_K_rt_sort_histogram, 1, BUF(block_begin));
    ARG(RT_K_rt_sort_histogram, 2, BUF(block_end));
    ARG(RT_K_rt_sort_histogram, 3, nbk);
    ARG(RT_K_rt_sort_histogram, 4, sh);
    ARG(RT_K_rt_sort_histogram, 5, bits);
    ARG(RT_K_rt_sort_histogram, 6, BUF(hist));
    ARG(RT_K_rt_sort_scan, 0, BUF(hist));
    ARG(RT_K_rt_sort_scan, 1, BUF(seg_begin));
    ARG(RT_K_rt_sort_scan, 2, BUF(seg_block_first));
    ARG(RT_K_rt_sort_scan, 3, BUF(seg_block_count));
    ARG(RT_K_rt_sort_scan, 4, ns);
    ARG(RT_K_rt_sort_scan, 5, bits);
    ARG(RT_K_rt_sort_scatter, 0, BUF(keys));
    ARG(RT_K_rt_sort_scatter, 1, BUF(vals));
    ARG(RT_K_rt_sort_scatter, 2, BUF(keys_alt));
    ARG(RT_K_rt_sort_scatter, 3, BUF(vals_alt));
    ARG(RT_K_rt_sort_scatter, 4, BUF(block_begin));
    ARG(RT_K_rt_sort_scatter, 5, BUF(block_end));
    ARG(RT_K_rt_sort_scatter, 6, nbk);
    ARG(RT_K_rt_sort_scatter, 7, sh);
    ARG(RT_K_rt_sort_scatter, 8, bits);
    ARG(RT_K_rt_sort_scatter, 9, BUF(hist));
    CHECK("clSetKernelArg (sort)");
    TRY(launch(e, RT_K_rt_sort_histogram, n_blocks, err));
    TRY(launch(e, RT_K_rt_sort_scan, n_segs, err));
    TRY(launch(e, RT_K_rt_sort_scatter, n_blocks, err));
    if (whole) {
      cl_mem t = BUF(keys);
      BUF(keys) = BUF(keys_alt), BUF(keys_alt) = t;
      t = BUF(vals);
      BUF(vals) = BUF(vals_alt), BUF(vals_alt) = t;
      size_t z = e->dev.buf_size[RT_BUF_keys];
      e->dev.buf_size[RT_BUF_keys] = e->dev.buf_size[RT_BUF_keys_alt];
      e->dev.buf_size[RT_BUF_keys_alt] = z;
      z = e->dev.buf_size[RT_BUF_vals];
      e->dev.buf_size[RT_BUF_vals] = e->dev.buf_size[RT_BUF_vals_alt];
      e->dev.buf_size[RT_BUF_vals_alt] = z;
    } else {
      ARG(RT_K_rt_sort_copy, 0, BUF(keys_alt));
      ARG(RT_K_rt_sort_copy, 1, BUF(vals_alt));
      ARG(RT_K_rt_sort_copy, 2, BUF(keys));
      ARG(RT_K_rt_sort_copy, 3, BUF(vals));
      ARG(RT_K_rt_sort_copy, 4, BUF(block_begin));
      ARG(RT_K_rt_sort_copy, 5, BUF(block_end));
      ARG(RT_K_rt_sort_copy, 6, nbk);
      CHECK("clSetKernelArg (sort copy)");
      TRY(launch(e, RT_K_rt_sort_copy, n_blocks, err));
    }
  }
  return RT_EOK;
error:
  return rc;
}

/* Reserves the four key/value buffers for n pairs. */
static rt_code_t reserve_pairs(rt_engine_t *e, size_t n, rt_error_t *err) {
  rt_code_t rc;
  if ((rc = rt_device_reserve(&e->dev, RT_BUF_keys, 8 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_keys_alt, 8 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_vals, 4 * n, err)) ||
      (rc = rt_device_reserve(&e->dev, RT_BUF_vals_alt, 4 * n, err)))
    return rc;
  return RT_EOK;
}

rt_code_t rt_engine_sort_pairs(rt_engine_t *e, uint64_t *keys, uint32_t *vals,
                               size_t n, unsigned lo_bit, unsigned hi_bit,
                               rt_error_t *err) {
  rt_code_t rc;
  if (n > RT_ENGINE_MAX_RAYS || hi_bit > 64 || lo_bit > hi_bit)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "sort_pairs needs n < 2^31 and 0 <= lo_bit <= hi_bit "
                        "<= 64");
  uint32_t begin = 0, count = (uint32_t)n;
  if ((rc = reserve_pairs(e, n, err)) ||
      (rc = upload(e, RT_BUF_keys, keys, 8 * n, err)) ||
      (rc = upload(e, RT_BUF_vals, vals, 4 * n, err)) ||
      (rc = sort_segments(e, &begin, &count, 1, lo_bit, hi_bit, 1, err)) ||
      (rc = download(e, RT_BUF_keys, 0, keys, 8 * n, err)) ||
      (rc = download(e, RT_BUF_vals, 0, vals, 4 * n, err)))
    return rc;
  return RT_EOK;
}

static int nodes_push(nodes_t *l, uint32_t first, uint32_t count, uint8_t level,
                      uint64_t cell, uint8_t sorted_to) {
  if (l->n == l->cap) {
    uint32_t cap = l->cap ? 2 * l->cap : 1024;
    void *p;
#define GROW(field)                                                            \
  if ((p = realloc(l->field, sizeof(*l->field) * cap)) == NULL)                \
    return -1;                                                                 \
  l->field = p;
    GROW(first)
    GROW(count)
    GROW(child_first)
    GROW(child_count)
    GROW(level)
    GROW(sorted_to)
    GROW(cell)
#undef GROW
    l->cap = cap;
  }
  uint32_t i = l->n++;
  l->first[i] = first;
  l->count[i] = count;
  l->child_first[i] = 0;
  l->child_count[i] = 0;
  l->level[i] = level;
  l->cell[i] = cell;
  l->sorted_to[i] = sorted_to;
  return 0;
}

static void nodes_free(nodes_t *l) {
  free(l->first), free(l->count), free(l->child_first);
  free(l->child_count), free(l->level), free(l->sorted_to), free(l->cell);
  memset(l, 0, sizeof(*l));
}

/* The fewest levels below a node of `count` rays that could bring every
 * part of it to leaf size, were its rays spread evenly: a lower bound on
 * what its largest part needs, so sorting that many levels at once never
 * sorts bits that no node needs for a uniform batch. */
static unsigned levels_needed(uint64_t count, uint32_t leaf_size,
                              unsigned most) {
  unsigned l = 0;
  uint64_t cap = leaf_size;
  while (count > cap && l < most) {
    l++;
    cap = cap > UINT64_MAX / 32 ? UINT64_MAX : cap * 32;
  }
  return l;
}

/* Sorts segments [begin[s], begin[s] + count[s]) of at most RT_LOCAL_MAX
 * pairs into full (key, index) order, first by key bits [lo, hi)
 * (kernels/sort.cl, rt_sort_local). */
static rt_code_t sort_local(rt_engine_t *e, const uint32_t *begin,
                            const uint32_t *count, uint32_t n_segs, cl_uint lo,
                            cl_uint hi, rt_error_t *err) {
  rt_code_t rc = RT_EOK;
  cl_int st = CL_SUCCESS;
  /* On a CPU each work-item reuses one scratch region as long as the
   * longest segment; elsewhere segments use their own offsets. */
  cl_uint ns = n_segs, chunk, stride = 0;
  for (uint32_t i = 0; i < n_segs && !e->dev.is_gpu; i++)
    if (count[i] > stride)
      stride = count[i];
  uint32_t items = task_items(e, n_segs, &chunk);
  if (stride) { /* per-item scratch regions in the spare pair buffers */
    size_t pairs = (size_t)items * stride;
    TRY(rt_device_reserve(&e->dev, RT_BUF_keys_alt, 8 * pairs, err));
    TRY(rt_device_reserve(&e->dev, RT_BUF_vals_alt, 4 * pairs, err));
  }
  TRY(upload(e, RT_BUF_seg_begin, begin, 4 * (size_t)n_segs, err));
  TRY(upload(e, RT_BUF_seg_count, count, 4 * (size_t)n_segs, err));
  ARG(RT_K_rt_sort_local, 0, BUF(keys));
  ARG(RT_K_rt_sort_local, 1, BUF(vals));
  ARG(RT_K_rt_sort_local, 2, BUF(keys_alt));
  ARG(RT_K_rt_sort_local, 3, BUF(vals_alt));
  ARG(RT_K_rt_sort_local, 4, BUF(seg_begin));
  ARG(RT_K_rt_sort_local, 5, BUF(seg_count));
  ARG(RT_K_rt_sort_local, 6, ns);
  ARG(RT_K_rt_sort_local, 7, chunk);
  ARG(RT_K_rt_sort_local, 8, lo);
  ARG(RT_K_rt_sort_local, 9, hi);
  ARG(RT_K_rt_sort_local, 10, stride);
  CHECK("clSetKernelArg (sort local)");
  TRY(launch(e, RT_K_rt_sort_local, items, err));
error:
  return rc;
}

/* Builds the tree below the roots level by level (SPEC section 6), and
 * leaves every node's pairs sorted by its full key. */
static rt_code_t build_tree(rt_engine_t *e, const rt_options_t *opt,
                            nodes_t *nodes, uint32_t *level_start,
                            double *t_sort, rt_error_t *err) {
  rt_code_t rc = RT_EOK;
  cl_int st = CL_SUCCESS;
  const unsigned depth = opt->max_depth;
  uint32_t ls = 0, le = nodes->n;
  level_start[0] = 0;
  unsigned m;
  for (m = 0; m < depth; m++) {
    /* Parents: the split nodes of level m, and of those the ones whose
     * pairs are not yet sorted below level m. */
    uint32_t n_par = 0, n_need = 0, need_max = 0;
    for (uint32_t i = ls; i < le; i++)
      if (nodes->count[i] > opt->leaf_size) {
        n_par++;
        if (nodes->sorted_to[i] == m) {
          n_need++;
          if (nodes->count[i] > need_max)
            need_max = nodes->count[i];
        }
      }
    if (n_par == 0)
      break;
    uint32_t *sc = scratch(e, 2 * (size_t)n_par * 32, err);
    if (sc == NULL)
      return RT_EOUT_OF_MEMORY;
    if (n_need > 0) {
      /* Short segments are sorted whole in cache; long ones by the levels
       * they need at least, over the whole device. */
      unsigned k = levels_needed(need_max, opt->leaf_size, depth - m);
      uint32_t *nb = malloc(16 * (size_t)n_need), *nc = nb + n_need;
      uint32_t *lb = nc + n_need, *lc = lb + n_need, j = 0, jl = 0;
      if (nb == NULL)
        return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
      for (uint32_t i = ls; i < le; i++)
        if (nodes->count[i] > opt->leaf_size && nodes->sorted_to[i] == m) {
          if (nodes->count[i] <= RT_LOCAL_MAX) {
            lb[jl] = nodes->first[i];
            lc[jl++] = nodes->count[i];
            nodes->sorted_to[i] = (uint8_t)depth;
          } else {
            nb[j] = nodes->first[i];
            nc[j++] = nodes->count[i];
            nodes->sorted_to[i] = (uint8_t)(m + k);
          }
        }
      double t0 = rt_now_s();
      rc = sort_segments(e, nb, nc, j, 5 * (depth - m - k), 5 * (depth - m), 0,
                         err);
      if (rc == RT_EOK && jl > 0) {
        unsigned extra = RT_LOCAL_EXTRA_LEVELS;
        if (m + k + extra > depth)
          extra = depth - m - k;
        rc = sort_local(e, lb, lc, jl, 5 * (depth - m - k - extra),
                        5 * (depth - m), err);
      }
      free(nb);
      if (rc != RT_EOK)
        return rc;
      if ((rc = finish(e, err)) != RT_EOK)
        return rc;
      *t_sort += rt_now_s() - t0;
      sc = scratch(e, 2 * (size_t)n_par * 32, err);
      if (sc == NULL)
        return RT_EOUT_OF_MEMORY;
    }
    uint32_t *pf = sc, *pc = sc + n_par, j = 0;
    for (uint32_t i = ls; i < le; i++)
      if (nodes->count[i] > opt->leaf_size) {
        pf[j] = nodes->first[i];
        pc[j++] = nodes->count[i];
      }
    if ((rc = upload(e, RT_BUF_seg_begin, pf, 4 * (size_t)n_par, err)) ||
        (rc = upload(e, RT_BUF_seg_count, pc, 4 * (size_t)n_par, err)) ||
        (rc = rt_device_reserve(&e->dev, RT_BUF_slot_first,
                                4 * 32 * (size_t)n_par, err)) ||
        (rc = rt_device_reserve(&e->dev, RT_BUF_slot_count,
                                4 * 32 * (size_t)n_par, err)))
      return rc;
    cl_uint np = n_par, shift = 5 * (depth - m - 1), chunk;
    uint32_t items = task_items(e, n_par, &chunk);
    ARG(RT_K_rt_tree_children, 0, BUF(keys));
    ARG(RT_K_rt_tree_children, 1, BUF(seg_begin));
    ARG(RT_K_rt_tree_children, 2, BUF(seg_count));
    ARG(RT_K_rt_tree_children, 3, np);
    ARG(RT_K_rt_tree_children, 4, chunk);
    ARG(RT_K_rt_tree_children, 5, shift);
    ARG(RT_K_rt_tree_children, 6, BUF(slot_first));
    ARG(RT_K_rt_tree_children, 7, BUF(slot_count));
    if (st != CL_SUCCESS)
      return rt_cl_fail(err, "clSetKernelArg (tree)", st);
    uint32_t *sf = sc, *scnt = sc + 32 * (size_t)n_par;
    if ((rc = launch(e, RT_K_rt_tree_children, items, err)) ||
        (rc = download(e, RT_BUF_slot_first, 0, sf, 4 * 32 * (size_t)n_par,
                       err)) ||
        (rc = download(e, RT_BUF_slot_count, 0, scnt, 4 * 32 * (size_t)n_par,
                       err)))
      return rc;
    /* Number the children breadth-first: parents in order, digits in
     * order. */
    j = 0;
    for (uint32_t i = ls; i < le; i++) {
      if (nodes->count[i] <= opt->leaf_size)
        continue;
      nodes->child_first[i] = nodes->n;
      uint8_t nc = 0;
      for (uint32_t d = 0; d < 32; d++) {
        uint32_t c = scnt[32 * (size_t)j + d];
        if (c == 0)
          continue;
        if (nodes_push(nodes, sf[32 * (size_t)j + d], c, (uint8_t)(m + 1),
                       (nodes->cell[i] << 5) | d, nodes->sorted_to[i]) < 0)
          return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
        nc++;
      }
      nodes->child_count[i] = nc;
      j++;
    }
    ls = le;
    le = nodes->n;
    level_start[m + 1] = ls;
  }
  for (unsigned l = m + 1; l <= depth + 1; l++)
    level_start[l] = nodes->n;
  (void)rc;
  return RT_EOK;
}

/* Puts the rays of every leaf in full key order (SPEC section 5): leaves
 * not yet sorted down to max_depth are sorted whole, in cache when short
 * enough, else by radix passes over the device. */
static rt_code_t sort_leaves(rt_engine_t *e, const rt_options_t *opt,
                             const nodes_t *nodes, rt_error_t *err) {
  rt_code_t rc = RT_EOK;
  const unsigned depth = opt->max_depth;
  uint32_t n_local = 0, n_big = 0;
  unsigned local_from = depth, big_from = depth;
  for (uint32_t i = 0; i < nodes->n; i++) {
    if (nodes->child_count[i] || nodes->count[i] < 2 ||
        nodes->sorted_to[i] >= depth)
      continue;
    if (nodes->count[i] <= RT_LOCAL_MAX) {
      n_local++;
      if (nodes->sorted_to[i] < local_from)
        local_from = nodes->sorted_to[i];
    } else {
      n_big++;
      if (nodes->sorted_to[i] < big_from)
        big_from = nodes->sorted_to[i];
    }
  }
  if (n_local + n_big == 0)
    return RT_EOK;
  uint32_t *lb = malloc(8 * (size_t)(n_local + n_big));
  if (lb == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  uint32_t *lc = lb + n_local, *bb = lc + n_local, *bc = bb + n_big;
  uint32_t jl = 0, jb = 0;
  for (uint32_t i = 0; i < nodes->n; i++) {
    if (nodes->child_count[i] || nodes->count[i] < 2 ||
        nodes->sorted_to[i] >= depth)
      continue;
    if (nodes->count[i] <= RT_LOCAL_MAX) {
      lb[jl] = nodes->first[i];
      lc[jl++] = nodes->count[i];
    } else {
      bb[jb] = nodes->first[i];
      bc[jb++] = nodes->count[i];
    }
  }
  /* A leaf's pairs share their key above bit 5 * (depth - sorted_to), so
   * sorting from the lowest such bit of all leaves is a full sort of each. */
  if (n_big > 0)
    TRY(sort_segments(e, bb, bc, n_big, 0, 5 * (depth - big_from), 0, err));
  if (n_local > 0)
    TRY(sort_local(e, lb, lc, n_local, 5 * (depth - local_from),
                   5 * (depth - local_from), err));
error:
  free(lb);
  return rc;
}

/* Node bounds (SPEC section 7): leaves from their rays, then each level's
 * internal nodes from their children, bottom up; then u, v widened. */
static rt_code_t node_bounds(rt_engine_t *e, const nodes_t *nodes,
                             const uint32_t *level_start, unsigned depth,
                             float *out, rt_error_t *err) {
  rt_code_t rc = RT_EOK;
  cl_int st = CL_SUCCESS;
  size_t nn = nodes->n;
  uint32_t *leaf = malloc(4 * nn), n_leaf = 0;
  if (leaf == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
  for (uint32_t i = 0; i < nn; i++)
    if (nodes->child_count[i] == 0)
      leaf[n_leaf++] = i;
  cl_uint nl = n_leaf, nnodes = (cl_uint)nn, chunk;
  uint32_t items = task_items(e, n_leaf, &chunk);
  TRY(upload(e, RT_BUF_node_first, nodes->first, 4 * nn, err));
  TRY(upload(e, RT_BUF_node_count, nodes->count, 4 * nn, err));
  TRY(upload(e, RT_BUF_node_child_first, nodes->child_first, 4 * nn, err));
  TRY(upload(e, RT_BUF_node_child_count, nodes->child_count, nn, err));
  TRY(upload(e, RT_BUF_leaf_ids, leaf, 4 * (size_t)n_leaf, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_box, 4 * 2 * RT_DIMS * nn, err));
  ARG(RT_K_rt_leaf_bounds, 0, BUF(records));
  ARG(RT_K_rt_leaf_bounds, 1, BUF(vals));
  ARG(RT_K_rt_leaf_bounds, 2, BUF(node_first));
  ARG(RT_K_rt_leaf_bounds, 3, BUF(node_count));
  ARG(RT_K_rt_leaf_bounds, 4, BUF(leaf_ids));
  ARG(RT_K_rt_leaf_bounds, 5, nl);
  ARG(RT_K_rt_leaf_bounds, 6, chunk);
  ARG(RT_K_rt_leaf_bounds, 7, BUF(box));
  ARG(RT_K_rt_combine_bounds, 0, BUF(node_child_first));
  ARG(RT_K_rt_combine_bounds, 1, BUF(node_child_count));
  ARG(RT_K_rt_combine_bounds, 5, BUF(box));
  cl_uint wchunk;
  uint32_t witems = task_items(e, (uint32_t)nn, &wchunk);
  ARG(RT_K_rt_widen_bounds, 0, BUF(node_count));
  ARG(RT_K_rt_widen_bounds, 1, nnodes);
  ARG(RT_K_rt_widen_bounds, 2, wchunk);
  ARG(RT_K_rt_widen_bounds, 3, BUF(box));
  CHECK("clSetKernelArg (node bounds)");
  TRY(launch(e, RT_K_rt_leaf_bounds, items, err));
  for (unsigned l = depth + 1; l-- > 0;) {
    cl_uint b = level_start[l], en = level_start[l + 1];
    if (en <= b)
      continue;
    cl_uint cchunk;
    uint32_t citems = task_items(e, en - b, &cchunk);
    ARG(RT_K_rt_combine_bounds, 2, b);
    ARG(RT_K_rt_combine_bounds, 3, en);
    ARG(RT_K_rt_combine_bounds, 4, cchunk);
    CHECK("clSetKernelArg (combine bounds)");
    TRY(launch(e, RT_K_rt_combine_bounds, citems, err));
  }
  TRY(launch(e, RT_K_rt_widen_bounds, witems, err));
  TRY(download(e, RT_BUF_box, 0, out, 4 * 2 * RT_DIMS * nn, err));
error:
  free(leaf);
  return rc;
}

rt_code_t rt_engine_build(rt_engine_t *e, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err) {
  double t_start = rt_now_s(), t, t2;
  rt_code_t rc;
  cl_int st = CL_SUCCESS;
  nodes_t nodes = {0};
  memset(out, 0, sizeof(*out));
  if ((rc = rt_options_check(opt, err)) != RT_EOK)
    return rc;
  if (batch->n > RT_ENGINE_MAX_RAYS)
    return rt_set_error(err, RT_ETOO_LARGE,
                        "a batch holds at most %u rays, got %zu",
                        RT_ENGINE_MAX_RAYS, batch->n);
  const uint32_t n = (uint32_t)batch->n, depth = opt->max_depth;
  const cl_uint cn = n, stride = n ? n : 1;

  /* 1. Classify: rays in, 5D points, faces and per-item partials out. */
  uint32_t items = ray_items(e, n);
  /* Chunks are whole groups of 8 rays (the kernels' vector width). */
  cl_uint chunk = ((n + items - 1) / items + 7) / 8 * 8, ci = items;
  TRY(stage_input(e, RT_BUF_origins, batch->origins, n, err));
  TRY(stage_input(e, RT_BUF_directions, batch->directions, n, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_pts, 4 * RT_DIMS * (size_t)stride,
                        err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_face, n, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_partial,
                        4 * 2 * RT_ROOTS * RT_DIMS * (size_t)items, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_counters, 4 * 9 * (size_t)items, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_bounds, 4 * 60, err));
  TRY(rt_device_reserve(&e->dev, RT_BUF_totals, 4 * 9, err));
  TRY(reserve_pairs(e, n, err));
  ARG(RT_K_rt_classify, 0, BUF(origins));
  ARG(RT_K_rt_classify, 1, BUF(directions));
  ARG(RT_K_rt_classify, 2, cn);
  ARG(RT_K_rt_classify, 3, chunk);
  ARG(RT_K_rt_classify, 4, BUF(pts));
  ARG(RT_K_rt_classify, 5, stride);
  ARG(RT_K_rt_classify, 6, BUF(face));
  ARG(RT_K_rt_classify, 7, BUF(partial));
  ARG(RT_K_rt_classify, 8, BUF(counters));
  /* Point records only when node bounds will read them. */
  cl_uint want_records = (opt->want & RT_WANT_NODE_BOUNDS) != 0;
  TRY(rt_device_reserve(&e->dev, RT_BUF_records,
                        want_records ? 32 * (size_t)stride : 32, err));
  ARG(RT_K_rt_classify, 9, BUF(records));
  ARG(RT_K_rt_classify, 10, want_records);
  CHECK("clSetKernelArg (classify)");
  TRY(launch(e, RT_K_rt_classify, items, err));
  TRY(finish(e, err));
  t = rt_now_s();
  out->timings.classify = t - t_start;

  /* 2. Root bounds and counts. */
  cl_uint full = opt->uv_bounds == RT_UV_FULL;
  ARG(RT_K_rt_reduce_bounds, 0, BUF(partial));
  ARG(RT_K_rt_reduce_bounds, 1, BUF(counters));
  ARG(RT_K_rt_reduce_bounds, 2, ci);
  ARG(RT_K_rt_reduce_bounds, 3, full);
  ARG(RT_K_rt_reduce_bounds, 4, BUF(bounds));
  ARG(RT_K_rt_reduce_bounds, 5, BUF(totals));
  CHECK("clSetKernelArg (bounds)");
  uint32_t totals[9];
  TRY(launch(e, RT_K_rt_reduce_bounds, 1, err));
  TRY(download(e, RT_BUF_bounds, 0, out->root_bounds, sizeof(out->root_bounds),
               err));
  TRY(download(e, RT_BUF_totals, 0, totals, sizeof(totals), err));
  uint32_t n_invalid = totals[6], n_valid = n - n_invalid;
  if (n_invalid > 0 && opt->invalid == RT_INVALID_REJECT) {
    rc =
        rt_invalid_error(err, n_invalid, totals[7], (rt_ray_status_t)totals[8]);
    goto error;
  }
  t2 = rt_now_s();
  out->timings.bounds = t2 - t;

  /* 3. Exact keys, from the root bounds still on the device. */
  cl_uint cdepth = depth;
  ARG(RT_K_rt_keys, 0, BUF(pts));
  ARG(RT_K_rt_keys, 1, stride);
  ARG(RT_K_rt_keys, 2, BUF(face));
  ARG(RT_K_rt_keys, 3, cn);
  ARG(RT_K_rt_keys, 4, chunk);
  ARG(RT_K_rt_keys, 5, BUF(bounds));
  ARG(RT_K_rt_keys, 6, cdepth);
  ARG(RT_K_rt_keys, 7, BUF(keys));
  ARG(RT_K_rt_keys, 8, BUF(vals));
  CHECK("clSetKernelArg (keys)");
  TRY(launch(e, RT_K_rt_keys, items, err));
  TRY(finish(e, err));
  t = rt_now_s();
  out->timings.keys = t - t2;

  /* 4. Sort by face and the levels every root needs at least, but only
   * as deep as it takes to cut an even batch into segments that the local
   * sort takes in cache. */
  unsigned l0 = 0;
  for (int f = 0; f < RT_ROOTS; f++) {
    unsigned l = levels_needed(totals[f], opt->leaf_size, depth);
    unsigned local = levels_needed(totals[f], RT_LOCAL_TARGET, depth);
    if (l > local)
      l = local;
    if (l > l0)
      l0 = l;
  }
  uint32_t all_begin = 0;
  TRY(sort_segments(e, &all_begin, &n, 1, 5 * (depth - l0), 5 * depth + 3, 1,
                    err));
  TRY(finish(e, err));
  t2 = rt_now_s();
  out->timings.sort = t2 - t;

  /* 5. The tree, refining the sort where nodes split deeper. */
  uint32_t offset = 0, level_start[RT_MAX_DEPTH + 2];
  for (uint32_t f = 0; f < RT_ROOTS; f++) {
    if (nodes_push(&nodes, offset, totals[f], 0, f, (uint8_t)l0) < 0)
      goto oom;
    offset += totals[f];
  }
  double refine = 0;
  TRY(build_tree(e, opt, &nodes, level_start, &refine, err));
  TRY(sort_leaves(e, opt, &nodes, err));
  TRY(finish(e, err));
  t = rt_now_s();
  out->timings.sort += refine;
  out->timings.tree = t - t2 - refine;

  /* 6. Node bounds, only when asked for. */
  if (opt->want & RT_WANT_NODE_BOUNDS) {
    out->node_bounds = malloc(4 * 2 * RT_DIMS * (size_t)nodes.n);
    if (out->node_bounds == NULL)
      goto oom;
    TRY(node_bounds(e, &nodes, level_start, depth, out->node_bounds, err));
  }
  t2 = rt_now_s();
  out->timings.node_bounds = t2 - t;

  /* 7. Output: perm, invalid rays, and only the arrays asked for. */
  out->n_rays = n;
  out->n_valid = n_valid;
  out->perm = malloc(4 * (size_t)(n_valid ? n_valid : 1));
  if (out->perm == NULL)
    goto oom;
  TRY(download(e, RT_BUF_vals, 0, out->perm, 4 * (size_t)n_valid, err));
  if (opt->invalid == RT_INVALID_SEPARATE) {
    out->n_invalid = n_invalid;
    out->invalid = malloc(4 * (size_t)(n_invalid ? n_invalid : 1));
    if (out->invalid == NULL)
      goto oom;
    TRY(download(e, RT_BUF_vals, 4 * (size_t)n_valid, out->invalid,
                 4 * (size_t)n_invalid, err));
  }
  out->depth = nodes.level[nodes.n - 1];
  out->n_nodes = nodes.n;
  out->first = nodes.first;
  out->count = nodes.count;
  out->child_first = nodes.child_first;
  out->child_count = nodes.child_count;
  out->level = nodes.level;
  out->cell = nodes.cell;
  free(nodes.sorted_to);
  memset(&nodes, 0, sizeof(nodes));
  if (opt->want & RT_WANT_LEAVES)
    TRY(rt_collect_leaves(out, err));
  rt_tree_keep_wanted(out, opt->want);
  t = rt_now_s();
  out->timings.output = t - t2;
  out->timings.total = t - t_start;
  return RT_EOK;

oom:
  rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory for the tree");
error:
  if (st != CL_SUCCESS && rc == RT_EOK)
    rc = rt_cl_fail(err, "OpenCL", st);
  clFinish(e->dev.queue);
  nodes_free(&nodes);
  rt_tree_free(out);
  return rc;
}

rt_engine_t *rt_engine_open(const rt_engine_config_t *cfg, rt_error_t *err) {
  rt_engine_t *e = calloc(1, sizeof(*e));
  if (e == NULL) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of host memory");
    return NULL;
  }
  if (rt_device_open(&e->dev, cfg, err) != RT_EOK) {
    free(e);
    return NULL;
  }
  const char *prof = getenv("RAYTREE_PROFILE");
  e->profile = prof != NULL && *prof && strcmp(prof, "0");
  return e;
}

void rt_engine_close(rt_engine_t *e) {
  if (e == NULL)
    return;
  if (e->profile) {
    static const char *const names[] = {
#define XX(name) #name,
        RT_KERNEL_MAP(XX)
#undef XX
    };
    fprintf(stderr, "raytree profile: kernel, calls, first call ms, "
                    "later calls ms\n");
    for (int k = 0; k < RT_K_COUNT; k++)
      if (e->kernel_calls[k])
        fprintf(stderr, "  %-20s %6u %9.2f %9.2f\n", names[k],
                e->kernel_calls[k], e->first_s[k] * 1e3, e->kernel_s[k] * 1e3);
  }
  rt_device_close(&e->dev);
  free(e->scratch);
  free(e);
}

const char *rt_engine_device_name(const rt_engine_t *e) {
  return e->dev.name;
}

int rt_engine_device_is_gpu(const rt_engine_t *e) {
  return e->dev.is_gpu;
}
