/* The request handlers (dispatch.h): decode, check, answer or hand the build
 * to the device. Every refusal is an rt_error_t made by rt_set_error. */
#include "server/daemon/dispatch.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "server/daemon/log.h"

static void count(rt_dispatch_t *d, rt_stat_id_t id, uint64_t n) {
  d->stats->counter[id] += n;
}

/* The counter of each error code, from RT_ERROR_TABLE; -1 for none. */
enum { RT_STAT_none = -1 };
static int error_counter(rt_code_t code) {
  switch (code) {
#define XX(name, wire, msg)
#define YY(name, counter)                                                      \
  case RT_E##name:                                                             \
    return RT_STAT_##counter;
    RT_ERROR_TABLE(XX, YY)
#undef XX
#undef YY
  default:
    return RT_STAT_none;
  }
}

void rt_answer_error(rt_dispatch_t *d, rt_answer_t *a, rt_code_t code,
                     const char *msg) {
  count(d, RT_STAT_errors, 1);
  int id = error_counter(code);
  if (id >= 0)
    count(d, (rt_stat_id_t)id, 1);
  rt_encoded_free(&a->enc);
  if (rt_proto_encode_error(code, msg, a->request_id, &a->enc) != RT_EOK)
    a->enc.head = NULL;
  a->ready = 1;
}

void rt_answer_free(rt_answer_t *a) {
  rt_encoded_free(&a->enc);
  rt_job_tree_free(&a->job);
  if (a->region != NULL)
    rt_region_unref(a->regions, a->region);
  a->region = NULL;
}

/* An encoder's result: the answer, or none at all when memory ran out. */
static void encoded(rt_answer_t *a, rt_code_t rc) {
  if (rc != RT_EOK)
    a->enc.head = NULL;
  a->ready = 1;
}

/* Nodes of a tree of n rays, at most: measured at 1.7 n with leaf_size 1
 * (docs/SCALING.md), far fewer with larger leaves. */
static uint64_t nodes_bound(uint32_t n, const rt_options_t *opt) {
  uint64_t leaf = opt->leaf_size ? opt->leaf_size : 1;
  uint64_t twice = 2 * (uint64_t)n;
  return 6 + (leaf < 16 ? twice : twice * 16 / leaf + 1);
}

uint64_t rt_build_answer_bytes(uint32_t n, const rt_options_t *opt) {
  uint64_t nodes = nodes_bound(n, opt);
  /* perm and invalid; per node its arrays (22 bytes), a leaf index, and
   * node bounds (40 bytes) when asked; meta and padding. */
  uint64_t per_node = 26 + (opt->want & RT_WANT_NODE_BOUNDS ? 40 : 0);
  return 8 * (uint64_t)n + nodes * per_node + 8192;
}

/* Memory a node of the tree takes while it is built: the tree's arrays,
 * its bounds and their copy out (docs/SCALING.md). */
#define RT_NODE_WORK_BYTES 190u

uint64_t rt_build_work_bytes(uint32_t n, const rt_options_t *opt) {
  /* Measured on PoCL's CPU device (docs/SCALING.md): about 96 bytes a ray
   * for keys, sort and classification, and up to 190 a node for the tree,
   * its bounds and its copy out. */
  return 96 * (uint64_t)n + nodes_bound(n, opt) * RT_NODE_WORK_BYTES +
         (1u << 20);
}

/* The estimated answer of a shared-memory build: its meta alone. */
#define RT_SHM_ANSWER_BYTES 8192u

/* The answer bytes every connection's answers may owe together, over all
 * answer types: --max-output-bytes. Its last 1/RT_OUTPUT_RESERVE_PART, the
 * reserve, takes only requests of connections that owe little: at most an
 * even share of the reserve among the connections owing answers (this one
 * counted). So connections that never read their answers fill at most
 * the rest, however many they are, and a client that reads its answers
 * still finds room for its next ones; while the reserve is in use, those
 * that read nothing are closed (conn.c, rt_conn_check_timeouts). The
 * first answer, when nothing is owed, always passes. */
static rt_code_t check_output(rt_dispatch_t *d, const rt_request_t *r,
                              uint64_t est, rt_error_t *err) {
  uint64_t max = d->cfg->max_output_bytes, held = d->output_held;
  uint64_t reserve = max / RT_OUTPUT_RESERVE_PART, pool = max - reserve;
  uint64_t share = reserve / (r->owing ? r->owing : 1);
  int fits_max = est <= max && held <= max - est;
  int fits_pool = est <= pool && held <= pool - est;
  int owes_little = est <= share && r->conn_owed <= share - est;
  if (held == 0 || (fits_max && (fits_pool || owes_little)))
    return RT_EOK;
  count(d, RT_STAT_limit_output, 1);
  if (r->conn_owed > 0)
    return rt_set_error(err, RT_EBUSY,
                        "the daemon owes %llu bytes of answers not yet read "
                        "(of %llu, --max-output-bytes), %llu of them to this "
                        "connection: read its answers before sending more, "
                        "or retry later",
                        (unsigned long long)held, (unsigned long long)max,
                        (unsigned long long)r->conn_owed);
  return rt_set_error(err, RT_EBUSY,
                      "the daemon owes %llu bytes of answers not yet read "
                      "(of %llu, --max-output-bytes): retry later or send "
                      "to another daemon",
                      (unsigned long long)held, (unsigned long long)max);
}

/* What a Pong owes: it echoes its Ping's meta; its slot's bookkeeping is
 * counted too (conn.c). */
static uint64_t answer_estimate(const rt_frame_header_t *h) {
  return RT_FRAME_HEADER_SIZE + (uint64_t)h->meta_len + 1024;
}

/* Refuses a build whose estimated memory cannot be had: over
 * --max-build-bytes (OUT_OF_MEMORY, the same every time here), or over
 * what RLIMIT_AS leaves (OUT_OF_MEMORY when nothing else runs, else BUSY).
 * RT_EOK when it fits. */
static rt_code_t check_memory(rt_dispatch_t *d, const rt_request_t *r,
                              rt_answer_t *a, rt_error_t *err) {
  uint32_t n = a->job.batch.n;
  uint64_t need = a->est_work = rt_build_work_bytes(n, &a->job.opt);
  /* A shared-memory build's answer is a meta message; its arrays go into
   * the region, which is already counted. */
  a->est_out =
      a->region ? RT_SHM_ANSWER_BYTES : rt_build_answer_bytes(n, &a->job.opt);
  if (need > d->cfg->max_build_bytes) {
    count(d, RT_STAT_limit_build_bytes, 1);
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "a build of %u rays with leaf_size %u needs about %llu "
                        "bytes of memory; this daemon allows %llu "
                        "(--max-build-bytes): send fewer rays or a larger "
                        "leaf_size",
                        n, a->job.opt.leaf_size, (unsigned long long)need,
                        (unsigned long long)d->cfg->max_build_bytes);
  }
  uint64_t heap_free = 0;
  uint64_t left = d->memory_left ? d->memory_left(d, &heap_free) : UINT64_MAX;
  /* Free heap serves the build's host arrays, the tree's (its nodes'
   * part of the estimate), never the engine's buffers, which it maps. */
  uint64_t host_part = nodes_bound(n, &a->job.opt) * RT_NODE_WORK_BYTES;
  if (left != UINT64_MAX)
    left += heap_free < host_part ? heap_free : host_part;
  if (left != UINT64_MAX && need + d->work_held > left) {
    count(d, RT_STAT_limit_build_bytes, 1);
    return rt_set_error(
        err, d->work_held ? RT_EBUSY : RT_EOUT_OF_MEMORY,
        "a build of %u rays with leaf_size %u needs about %llu "
        "bytes of memory; the daemon's address-space limit "
        "(RLIMIT_AS) leaves %llu%s: send fewer rays or a "
        "larger leaf_size, or raise the limit",
        n, a->job.opt.leaf_size, (unsigned long long)need,
        (unsigned long long)(left > d->work_held ? left - d->work_held : 0),
        d->work_held ? " beside the builds queued" : "");
  }
  return check_output(d, r, a->est_out, err);
}

static void submit_build(rt_dispatch_t *d, const rt_request_t *r,
                         rt_answer_t *a);

static void handle_BUILD_REQUEST(rt_dispatch_t *d, rt_request_t *r,
                                 const rt_frame_header_t *h,
                                 const uint8_t *meta, const uint8_t *data,
                                 rt_answer_t *a) {
  rt_proto_limits_t limits = {d->cfg->max_rays};
  rt_error_t err = {0};
  uint32_t n = 0;
  rt_code_t rc = rt_proto_decode_build(meta, h->meta_len, h->data_len, &limits,
                                       &a->job.opt, &n, &err);
  if (rc == RT_ETOO_LARGE)
    count(d, RT_STAT_limit_rays, 1);
  if (rc == RT_EOK && d->stopping)
    rc = rt_set_error(&err, RT_ESHUTTING_DOWN,
                      "the daemon is shutting down: send the request to "
                      "another daemon or retry when it is back");
  if (rc != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  const float *rays = (const float *)data;
  a->job.batch.origins = rays;
  a->job.batch.directions = rays + 3 * (size_t)n;
  a->job.batch.n = n;
  submit_build(d, r, a);
}

/* Hands a decoded build (a->job's batch and options set) to the device
 * after the memory checks; answers the refusal when there is one. */
static void submit_build(rt_dispatch_t *d, const rt_request_t *r,
                         rt_answer_t *a) {
  rt_error_t err = {0};
  rt_code_t rc;
  if ((rc = check_memory(d, r, a, &err)) != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  if (d->submit(d, &a->job) < 0) {
    count(d, RT_STAT_limit_queue, 1);
    rt_set_error(&err, RT_EBUSY,
                 "the device queue is full (%u builds waiting, "
                 "--queue-depth): retry later or send to another daemon",
                 d->cfg->queue_depth);
    rt_answer_error(d, a, RT_EBUSY, err.msg);
    return;
  }
  a->queued = 1;
  d->work_held += a->est_work;
}

/* What a shared-memory request on TCP is told. */
#define RT_SHM_UNIX_ONLY                                                       \
  "shared-memory regions work only on the Unix socket (descriptors cannot "    \
  "travel over TCP): send inline BUILD_REQUEST frames"

/* Registers the memfd that came with the frame (section 12.2). */
/* libuv takes at most 64 descriptors from one read (UV__CMSG_FD_COUNT);
 * the kernel closes the rest. So 64 seen may mean more were sent. */
#define RT_FDS_SEEN_MAX 64u

static const char *fds_at_least(const rt_request_t *r) {
  return r->n_fds >= RT_FDS_SEEN_MAX ? "at least " : "";
}

/* A descriptor came but the daemon could not keep it: at its open-file
 * limit that is the daemon's state, not the client's fault, and a retry
 * may succeed. */
static rt_code_t fd_not_kept(const rt_request_t *r, rt_error_t *err) {
  if (r->fd_errno == EMFILE || r->fd_errno == ENFILE)
    return rt_set_error(err, RT_EBUSY,
                        "the daemon is out of file descriptors (%s) and "
                        "could not keep the memfd: retry later, or ask its "
                        "operator to raise the open-file limit (ulimit -n, "
                        "LimitNOFILE=)",
                        strerror(r->fd_errno));
  return rt_set_error(err, RT_EBUSY,
                      "the daemon could not keep the memfd that came with "
                      "REGISTER_REGION (%s): retry later",
                      strerror(r->fd_errno ? r->fd_errno : EBADF));
}

static void handle_REGISTER_REGION(rt_dispatch_t *d, rt_request_t *r,
                                   const rt_frame_header_t *h,
                                   const uint8_t *meta, const uint8_t *data,
                                   rt_answer_t *a) {
  (void)data;
  rt_error_t err = {0};
  uint64_t want = 0, size = 0;
  uint32_t id = 0;
  int fd = r->n_fds > 0 ? r->fd : -1;
  r->fd = -1; /* ours to close, whatever happens */
  rt_code_t rc = rt_proto_decode_register(meta, h->meta_len, &want, &err);
  if (rc == RT_EOK && !r->is_unix)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT, RT_SHM_UNIX_ONLY);
  else if (rc == RT_EOK && r->n_fds == 0 && r->fds_short)
    rc = rt_set_error(&err, RT_EBUSY,
                      "REGISTER_REGION came without a file descriptor while "
                      "the daemon is at its open-file limit, where the "
                      "kernel drops descriptors it cannot hold: retry "
                      "later, or ask its operator to raise the limit "
                      "(ulimit -n, LimitNOFILE=)");
  else if (rc == RT_EOK && r->n_fds == 0)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT,
                      "REGISTER_REGION came without a file descriptor: send "
                      "one memfd with SCM_RIGHTS on the frame's bytes");
  else if (rc == RT_EOK && r->n_fds > 1)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT,
                      "REGISTER_REGION came with %s%u file descriptors: send "
                      "exactly one memfd per registration",
                      fds_at_least(r), r->n_fds);
  else if (rc == RT_EOK && fd < 0)
    rc = fd_not_kept(r, &err);
  if (rc == RT_EOK) {
    rt_shm_limits_t lim = {d->cfg->max_regions, d->cfg->max_shm_bytes,
                           d->cfg->max_buffered_bytes, d->cfg->max_frame_bytes};
    rc = rt_regions_add(r->regions, &lim, fd, want, &id, &size, &err);
    fd = -1; /* closed by rt_regions_add */
  }
  if (fd >= 0)
    close(fd);
  if (rc != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  encoded(a, rt_proto_encode_region(id, size, h->request_id, &a->enc));
}

static void handle_UNREGISTER_REGION(rt_dispatch_t *d, rt_request_t *r,
                                     const rt_frame_header_t *h,
                                     const uint8_t *meta, const uint8_t *data,
                                     rt_answer_t *a) {
  (void)data;
  rt_error_t err = {0};
  uint32_t id = 0;
  rt_code_t rc = rt_proto_decode_unregister(meta, h->meta_len, &id, &err);
  if (rc == RT_EOK && !r->is_unix)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT, RT_SHM_UNIX_ONLY);
  if (rc == RT_EOK)
    rc = rt_regions_remove(r->regions, id, &err);
  if (rc != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  encoded(a, rt_proto_encode_region(id, 0, h->request_id, &a->enc));
}

/* Descriptors that came with any frame but a registration are closed
 * unused, and the frame is refused. */
static void refuse_fds(rt_dispatch_t *d, rt_request_t *r,
                       const rt_frame_header_t *h, rt_answer_t *a) {
  if (r->fd >= 0)
    close(r->fd);
  r->fd = -1;
  rt_error_t err;
  rt_set_error(&err, RT_EINVALID_ARGUMENT,
               "%s%u file descriptors came with a %s frame: only "
               "REGISTER_REGION (16) carries one, and nothing else was done "
               "with this request",
               fds_at_least(r), r->n_fds, rt_msg_type_name(h->type));
  rt_answer_error(d, a, RT_EINVALID_ARGUMENT, err.msg);
}

/* rt_perm_place_fn of a shared-memory build (on the device thread): perm
 * is the first array of the output area (rt_proto_encode_tree_into places
 * it at out_offset, 8-aligned), so the engine writes it there, but only
 * where the whole answer fits and its client is still there: else it is
 * answered inline with nothing of the area written (docs/PROTOCOL.md
 * section 12.3), or dropped. */
static uint32_t *perm_in_region(void *ctx, const rt_tree_t *t) {
  rt_answer_t *a = ctx;
  /* A client that is gone gets nothing more written into its memory
   * (conn_close); only a download already under way may still land. */
  if (atomic_load(&a->job.abandoned))
    return NULL;
  uint64_t need =
      rt_proto_tree_bytes(t) + rt_frame_align(4 * (uint64_t)t->n_valid);
  a->in_region = need <= a->out_size;
  return a->in_region ? a->job.perm_into : NULL;
}

/* A build whose rays are read in place from a region and whose answer
 * goes into it (docs/PROTOCOL.md section 12.3). */
static void handle_BUILD_SHM_REQUEST(rt_dispatch_t *d, rt_request_t *r,
                                     const rt_frame_header_t *h,
                                     const uint8_t *meta, const uint8_t *data,
                                     rt_answer_t *a) {
  (void)data;
  rt_proto_limits_t limits = {d->cfg->max_rays};
  rt_proto_shm_build_t req;
  rt_error_t err = {0};
  rt_shm_region_t *g = NULL;
  rt_code_t rc = rt_proto_decode_shm_build(meta, h->meta_len, &limits, &req,
                                           &a->job.opt, &err);
  if (rc == RT_ETOO_LARGE)
    count(d, RT_STAT_limit_rays, 1);
  if (rc == RT_EOK && !r->is_unix)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT, RT_SHM_UNIX_ONLY);
  if (rc == RT_EOK &&
      (g = rt_regions_find(r->regions, req.region, &err)) == NULL)
    rc = err.code;
  if (rc == RT_EOK)
    rc = rt_region_check_build(g, &req, &err);
  if (rc == RT_EOK && req.out_size < 4 * (uint64_t)req.n_rays)
    rc = rt_set_error(&err, RT_EINVALID_ARGUMENT,
                      "out_size %llu cannot hold the answer of %u rays (its "
                      "perm and invalid arrays alone take 4 bytes a ray): "
                      "give an output area of rt_shm_out_bytes(n_rays, "
                      "options) bytes",
                      (unsigned long long)req.out_size, req.n_rays);
  if (rc == RT_EOK && d->stopping)
    rc = rt_set_error(&err, RT_ESHUTTING_DOWN,
                      "the daemon is shutting down: send the request to "
                      "another daemon or retry when it is back");
  if (rc != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  a->job.batch.origins = (const float *)(g->base + req.origins_offset);
  a->job.batch.directions = (const float *)(g->base + req.directions_offset);
  a->job.batch.n = req.n_rays;
  a->regions = r->regions;
  a->region = g;
  a->out_offset = req.out_offset;
  a->out_size = req.out_size;
  a->job.perm_into = (uint32_t *)(g->base + req.out_offset);
  a->job.perm_place = perm_in_region;
  a->job.perm_ctx = a;
  g->refs++;
  submit_build(d, r, a);
}

static void handle_PING(rt_dispatch_t *d, rt_request_t *r,
                        const rt_frame_header_t *h, const uint8_t *meta,
                        const uint8_t *data, rt_answer_t *a) {
  (void)d, (void)r, (void)data;
  encoded(a, rt_proto_encode_pong(meta, h->meta_len, h->request_id, &a->enc));
}

static void handle_INFO_REQUEST(rt_dispatch_t *d, rt_request_t *r,
                                const rt_frame_header_t *h, const uint8_t *meta,
                                const uint8_t *data, rt_answer_t *a) {
  (void)r, (void)meta, (void)data;
  rt_proto_named_t limits[RT_INFO_LIMITS];
  rt_config_info_limits(d->cfg, limits);
  rt_proto_info_t info = {d->device_name, d->device_is_gpu, limits,
                          RT_INFO_LIMITS};
  encoded(a, rt_proto_encode_info(&info, h->request_id, &a->enc));
}

static void handle_STATS_REQUEST(rt_dispatch_t *d, rt_request_t *r,
                                 const rt_frame_header_t *h,
                                 const uint8_t *meta, const uint8_t *data,
                                 rt_answer_t *a) {
  (void)r, (void)meta, (void)data;
  rt_stats_view_t v;
  rt_stats_view(d->stats, &v);
  v.msg.queue_depth = d->queue_depth(d);
  v.msg.connections = d->connections;
  v.msg.uptime_s = rt_stats_uptime_s(d->stats);
  encoded(a, rt_proto_encode_stats(&v.msg, h->request_id, &a->enc));
}

/* "BUILD_REQUEST (1), INFO_REQUEST (4), ...": every request type, from
 * RT_MSG_MAP. */
#define RT_REQUEST_NAME_REQUEST(name, number) #name " (" #number "), "
#define RT_REQUEST_NAME_ANSWER(name, number)
#define XX(name, number, kind) RT_REQUEST_NAME_##kind(name, number)
static const char request_names[] = RT_MSG_MAP(XX);
#undef XX

static void handle_unknown(rt_dispatch_t *d, rt_request_t *r,
                           const rt_frame_header_t *h, const uint8_t *meta,
                           const uint8_t *data, rt_answer_t *a) {
  (void)r, (void)meta, (void)data;
  rt_error_t err;
  rt_set_error(&err, RT_EPROTOCOL,
               "frame type %u (%s) is not a request: send one of %.*s", h->type,
               rt_msg_type_name(h->type), (int)sizeof(request_names) - 3,
               request_names);
  rt_answer_error(d, a, RT_EPROTOCOL, err.msg);
}

typedef void (*handler_t)(rt_dispatch_t *d, rt_request_t *r,
                          const rt_frame_header_t *h, const uint8_t *meta,
                          const uint8_t *data, rt_answer_t *a);

/* Each request type's handler, from RT_MSG_MAP; answers have none. */
#define RT_HANDLER_REQUEST(name) [RT_MSG_##name] = handle_##name,
#define RT_HANDLER_ANSWER(name)
#define XX(name, number, kind) RT_HANDLER_##kind(name)
static const handler_t handlers[] = {RT_MSG_MAP(XX)};
#undef XX

void rt_dispatch_frame(rt_dispatch_t *d, rt_request_t *r,
                       const rt_frame_header_t *h, const uint8_t *meta,
                       const uint8_t *data, rt_answer_t *a) {
  count(d, RT_STAT_requests, 1);
  a->request_id = h->request_id;
  handler_t handle = h->type < sizeof(handlers) / sizeof(*handlers) &&
                             handlers[h->type] != NULL
                         ? handlers[h->type]
                         : handle_unknown;
  if (r->n_fds > 0 && h->type != RT_MSG_REGISTER_REGION) {
    refuse_fds(d, r, h, a);
    return;
  }
  /* Builds are checked against the budget by their own estimate
   * (check_memory), a Pong (as large as its Ping's meta) here. Every other
   * answer is small, and at most --max-inflight of them a connection:
   * refusing Stats would blind monitoring, and UNREGISTER_REGION frees
   * budget. */
  rt_error_t err;
  if (h->type == RT_MSG_PING &&
      check_output(d, r, answer_estimate(h), &err) != RT_EOK) {
    rt_answer_error(d, a, RT_EBUSY, err.msg);
    return;
  }
  handle(d, r, h, meta, data, a);
}

/* a's job left the device (done, cancelled or dropped): the memory its
 * estimate held is free again. The one place that gives it back. */
static void job_ended(rt_dispatch_t *d, rt_answer_t *a) {
  a->queued = 0;
  d->work_held -= a->est_work;
}

void rt_dispatch_job_cancelled(rt_dispatch_t *d, rt_answer_t *a) {
  job_ended(d, a);
  count(d, RT_STAT_builds_cancelled, 1);
}

void rt_dispatch_job_dropped(rt_dispatch_t *d, rt_answer_t *a) {
  job_ended(d, a);
  count(d, RT_STAT_clients_gone, 1);
}

void rt_dispatch_job_done(rt_dispatch_t *d, rt_answer_t *a, double server_s) {
  rt_job_t *job = &a->job;
  job_ended(d, a);
  if (job->rc != RT_EOK) {
    rt_log(job->rc == RT_EDEVICE_ERROR ? RT_LOG_ERROR : RT_LOG_DEBUG,
           "build refused: %s: %s", rt_code_name(job->rc), job->err.msg);
    rt_answer_error(d, a, job->rc, job->err.msg);
    return;
  }
  rt_error_t err;
  rt_code_t rc;
  uint32_t n_rays = job->tree.n_rays; /* a region's tree is freed below */
  if (a->region != NULL && a->in_region) {
    /* The one copy of the answer: the engine's arrays into the region,
     * but for perm, which the engine wrote there (perm_in_region said the
     * whole answer fits). */
    rt_proto_out_area_t area = {a->region->id, a->region->base, a->out_offset,
                                a->out_size};
    rc = rt_proto_encode_tree_into(&job->tree, a->request_id, server_s, &area,
                                   &a->enc, &err);
    rt_job_tree_free(job);
  } else {
    /* Inline, and so is a shared-memory build whose answer did not fit its
     * output area (docs/PROTOCOL.md section 12.3): the build is not lost,
     * and nothing was written into the region. */
    if (a->region != NULL)
      count(d, RT_STAT_shm_answered_inline, 1);
    rc = rt_proto_encode_tree(&job->tree, a->request_id, server_s, &a->enc,
                              &err);
  }
  if (rc != RT_EOK) {
    rt_answer_error(d, a, rc, err.msg);
    return;
  }
  a->ready = 1;
  count(d, RT_STAT_builds, 1);
  count(d, RT_STAT_rays, n_rays);
}
