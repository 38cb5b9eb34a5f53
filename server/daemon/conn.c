/* Connections: reading frames straight into their final buffers, answering
 * in request order, backpressure and timeouts (docs/PROTOCOL.md). Handlers
 * never free a connection: they close it, and memory goes when the close
 * callback has run and no answer slot refers to it any more. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "log.h"
#include "server.h"

/* How long a goodbye waits for the client's EOF while draining its input,
 * at most (and never longer than --slow-timeout). */
#define RT_DRAIN_MAX_S 1.0

static void conn_close(rt_conn_t *c);
static void conn_flush(rt_conn_t *c);

static void count(rt_server_t *s, rt_stat_id_t id, uint64_t n) {
  s->stats.counter[id] += n;
}

/* Frees the frame a connection is reading and returns its bytes to the
 * server's --max-buffered-bytes budget. */
static void conn_frame_release(rt_conn_t *c) {
  free(c->frame);
  c->frame = NULL;
  c->server->buffered -= c->frame_bytes;
  c->frame_bytes = 0;
}

/* The same for the request bytes an answer slot still holds. */
static void slot_frame_release(rt_pending_t *p) {
  free(p->frame);
  p->frame = NULL;
  p->conn->server->buffered -= p->frame_bytes;
  p->frame_bytes = 0;
}

static void conn_free_if_done(rt_conn_t *c) {
  if ((c->flags & RT_CONN_CLOSED) && c->refs == 0) {
    rt_server_t *s = c->server;
    conn_frame_release(c);
    free(c);
    s->live_conns--;
    rt_server_maybe_finish(s);
  }
}

/* Releases an answer slot that is no longer in the connection's queue. */
static void slot_free(rt_pending_t *p) {
  rt_conn_t *c = p->conn;
  rt_encoded_free(&p->enc);
  rt_tree_free(&p->job.tree);
  slot_frame_release(p);
  free(p);
  c->refs--;
  conn_free_if_done(c);
}

static void slot_unlink(rt_conn_t *c, rt_pending_t *p) {
  rt_pending_t **at = &c->head, *prev = NULL;
  while (*at && *at != p) {
    prev = *at;
    at = &(*at)->next;
  }
  if (*at == NULL)
    return;
  *at = p->next;
  if (c->tail == p)
    c->tail = prev;
  c->n_pending--;
}

static rt_pending_t *slot_new(rt_conn_t *c, uint32_t request_id) {
  rt_pending_t *p = calloc(1, sizeof(*p));
  if (p == NULL)
    return NULL;
  p->conn = c;
  p->request_id = request_id;
  p->received_ns = uv_hrtime();
  p->job.owner = p;
  c->refs++;
  if (c->tail)
    c->tail->next = p;
  else
    c->head = p;
  c->tail = p;
  c->n_pending++;
  return p;
}

/* Makes p an Error answer and counts it under its code. */
static void slot_error(rt_pending_t *p, rt_code_t code, const char *msg) {
  rt_server_t *s = p->conn->server;
  count(s, RT_STAT_errors, 1);
  switch (code) {
  case RT_EINVALID_RAY:
    count(s, RT_STAT_error_invalid_ray, 1);
    break;
  case RT_EINVALID_ARGUMENT:
    count(s, RT_STAT_error_invalid_argument, 1);
    break;
  case RT_ETOO_LARGE:
    count(s, RT_STAT_error_too_large, 1);
    break;
  case RT_EBUSY:
    count(s, RT_STAT_error_busy, 1);
    break;
  case RT_EDEVICE_ERROR:
  case RT_ENO_DEVICE:
  case RT_EOUT_OF_MEMORY:
    count(s, RT_STAT_error_device, 1);
    break;
  case RT_EPROTOCOL:
    count(s, RT_STAT_error_protocol, 1);
    break;
  case RT_ESHUTTING_DOWN:
    count(s, RT_STAT_error_shutting_down, 1);
    break;
  default:
    break;
  }
  rt_encoded_free(&p->enc);
  if (rt_proto_encode_error(code, msg, p->request_id, &p->enc) != RT_EOK)
    p->enc.head = NULL;
  p->ready = 1;
}

/* Answers with an error and closes after it: the framing is lost. */
static void conn_refuse(rt_conn_t *c, rt_code_t code, const char *msg,
                        rt_stat_id_t why) {
  count(c->server, why, 1);
  rt_log(RT_LOG_WARN, "closing a connection: %s: %s", rt_code_name(code), msg);
  rt_pending_t *p = slot_new(c, c->fh.request_id);
  if (p != NULL)
    slot_error(p, code, msg);
  c->flags |= RT_CONN_FAREWELL;
  uv_read_stop(&c->h.stream);
  conn_flush(c);
}

static int over_marks(const rt_conn_t *c) {
  const rt_config_t *cfg = &c->server->cfg;
  return c->n_pending >= cfg->max_inflight ||
         c->h.stream.write_queue_size >= cfg->max_queued_out;
}

static void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf);
static void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf);

static void conn_resume_if_below(rt_conn_t *c) {
  if (!(c->flags & RT_CONN_PAUSED) || (c->flags & RT_CONN_CLOSING) ||
      (c->flags & RT_CONN_FAREWELL) || c->server->stopping || over_marks(c))
    return;
  c->flags &= ~RT_CONN_PAUSED;
  uv_read_start(&c->h.stream, on_alloc, on_read);
}

static void on_drain_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
  (void)h, (void)suggested;
  static char discard[65536]; /* loop thread only */
  buf->base = discard;
  buf->len = sizeof(discard);
}

static void on_drain_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *b) {
  (void)b;
  if (nread < 0)
    conn_close(st->data);
}

/* Our side is shut: read and drop what the client still sends until its
 * EOF, so closing does not reset the connection (and lose our answers in
 * flight to it); rt_conn_check_timeouts bounds the wait. */
static void on_shutdown(uv_shutdown_t *req, int status) {
  rt_conn_t *c = req->data;
  if (status < 0 || (c->flags & RT_CONN_EOF) || (c->flags & RT_CONN_CLOSING)) {
    conn_close(c);
    return;
  }
  c->flags |= RT_CONN_DRAIN;
  c->drain_since_ns = uv_hrtime();
  uv_read_start(&c->h.stream, on_drain_alloc, on_drain_read);
}

/* Says goodbye to a connection owing no answers: shuts our side, drains. */
static void conn_close_if_farewell_done(rt_conn_t *c) {
  if (!(c->flags & RT_CONN_FAREWELL) || c->head != NULL ||
      c->h.stream.write_queue_size != 0 || c->refs != 0 ||
      (c->flags & (RT_CONN_CLOSING | RT_CONN_DRAIN)) ||
      c->shutdown.data != NULL)
    return;
  c->shutdown.data = c;
  if (uv_shutdown(&c->shutdown, &c->h.stream, on_shutdown) < 0)
    conn_close(c);
}

static void on_write(uv_write_t *req, int status) {
  rt_pending_t *p = req->data;
  rt_conn_t *c = p->conn;
  c->last_activity_ns = c->write_progress_ns = uv_hrtime();
  int closed = (c->flags & RT_CONN_CLOSED) != 0;
  slot_free(p);
  if (closed)
    return;
  if (status < 0 && status != UV_ECANCELED) {
    conn_close(c);
    return;
  }
  conn_resume_if_below(c);
  conn_close_if_farewell_done(c);
}

/* Writes every ready answer at the head of the queue, in order. */
static void conn_flush(rt_conn_t *c) {
  rt_server_t *s = c->server;
  while (c->head && c->head->ready && !(c->flags & RT_CONN_CLOSING)) {
    rt_pending_t *p = c->head;
    c->head = p->next;
    if (c->head == NULL)
      c->tail = NULL;
    c->n_pending--;
    if (p->enc.head == NULL) { /* could not even encode an error */
      slot_free(p);
      conn_close(c);
      return;
    }
    /* uv_buf_t holds a size_t on Unix: set it directly, since
     * uv_buf_init would cut an array over 4 GiB to 32 bits. */
    uv_buf_t bufs[RT_MAX_PARTS + 1];
    bufs[0].base = (char *)p->enc.head;
    bufs[0].len = p->enc.head_len;
    uint64_t bytes = p->enc.head_len;
    for (int i = 0; i < p->enc.n_parts; i++) {
      bufs[i + 1].base = (char *)p->enc.part[i].base;
      bufs[i + 1].len = p->enc.part[i].len;
      bytes += p->enc.part[i].len;
    }
    p->write.data = p;
    if (c->h.stream.write_queue_size == 0)
      c->write_progress_ns = uv_hrtime();
    int r = uv_write(&p->write, &c->h.stream, bufs,
                     (unsigned)p->enc.n_parts + 1, on_write);
    if (r < 0) {
      slot_free(p);
      conn_close(c);
      return;
    }
    count(s, RT_STAT_bytes_out, bytes);
    rt_stats_latency(&s->stats, (double)(uv_hrtime() - p->received_ns) / 1e6);
  }
  conn_close_if_farewell_done(c);
}

/* A whole frame is in c->frame: turn it into an answer slot. */
static void frame_complete(rt_conn_t *c) {
  rt_server_t *s = c->server;
  rt_frame_header_t *h = &c->fh;
  count(s, RT_STAT_requests, 1);
  rt_pending_t *p = slot_new(c, h->request_id);
  c->hdr_got = 0;
  c->read_progress_ns = 0;
  if (p == NULL) {
    conn_frame_release(c);
    conn_close(c);
    return;
  }
  /* The request's bytes pass to its answer slot. */
  uint8_t *frame = p->frame = c->frame;
  p->frame_bytes = c->frame_bytes;
  c->frame = NULL;
  c->frame_bytes = 0;
  rt_error_t err = {0};
  switch (h->type) {
  case RT_MSG_BUILD_REQUEST: {
    rt_proto_limits_t limits = {s->cfg.max_rays};
    uint32_t n = 0;
    rt_code_t rc = rt_proto_decode_build(frame, h->meta_len, h->data_len,
                                         &limits, &p->job.opt, &n, &err);
    if (rc == RT_ETOO_LARGE)
      count(s, RT_STAT_limit_rays, 1);
    if (rc == RT_EOK && s->stopping)
      rc = rt_set_error(&err, RT_ESHUTTING_DOWN,
                        "the daemon is shutting down: send the request to "
                        "another daemon or retry when it is back");
    if (rc != RT_EOK) {
      slot_error(p, rc, err.msg);
      break;
    }
    const float *rays = (const float *)(frame + c->data_off);
    p->job.batch.origins = rays;
    p->job.batch.directions = rays + 3 * (size_t)n;
    p->job.batch.n = n;
    if (rt_queue_push(&s->queue, &p->job) < 0) {
      count(s, RT_STAT_limit_queue, 1);
      char msg[160];
      snprintf(msg, sizeof(msg),
               "the device queue is full (%u builds waiting, --queue-depth): "
               "retry later or send to another daemon",
               s->cfg.queue_depth);
      slot_error(p, RT_EBUSY, msg);
    }
    break;
  }
  case RT_MSG_PING:
    if (rt_proto_encode_pong(frame, h->meta_len, h->request_id, &p->enc) !=
        RT_EOK)
      p->enc.head = NULL;
    p->ready = 1;
    break;
  case RT_MSG_INFO_REQUEST: {
    const rt_proto_named_t limits[] = {
        {"max_rays", s->cfg.max_rays},
        {"max_frame_bytes", s->cfg.max_frame_bytes},
        {"max_connections", s->cfg.max_connections},
        {"queue_depth", s->cfg.queue_depth},
        {"idle_timeout_ms", (uint64_t)(s->cfg.idle_timeout_s * 1e3)},
        {"slow_timeout_ms", (uint64_t)(s->cfg.slow_timeout_s * 1e3)},
        {"max_inflight", s->cfg.max_inflight},
        {"max_queued_output", s->cfg.max_queued_out},
        {"max_buffered_bytes", s->cfg.max_buffered_bytes},
        {"max_meta_bytes", RT_MAX_META_BYTES},
        {"max_leaf_size", RT_MAX_LEAF_SIZE},
        {"max_depth", RT_MAX_DEPTH},
    };
    rt_proto_info_t info = {rt_engine_device_name(s->engine),
                            rt_engine_device_is_gpu(s->engine), limits,
                            sizeof(limits) / sizeof(*limits)};
    if (rt_proto_encode_info(&info, h->request_id, &p->enc) != RT_EOK)
      p->enc.head = NULL;
    p->ready = 1;
    break;
  }
  case RT_MSG_STATS_REQUEST: {
    rt_stats_view_t v;
    rt_stats_view(&s->stats, &v);
    v.msg.queue_depth = rt_queue_depth(&s->queue);
    v.msg.connections = s->n_conns;
    v.msg.uptime_s = (double)uv_hrtime() / 1e9 - s->stats.started;
    if (rt_proto_encode_stats(&v.msg, h->request_id, &p->enc) != RT_EOK)
      p->enc.head = NULL;
    p->ready = 1;
    break;
  }
  default: {
    char msg[160];
    snprintf(msg, sizeof(msg),
             "frame type %u (%s) is not a request: send BUILD_REQUEST (1), "
             "INFO_REQUEST (4), STATS_REQUEST (6) or PING (8)",
             h->type, rt_msg_type_name(h->type));
    slot_error(p, RT_EPROTOCOL, msg);
  }
  }
  if (p->ready) /* nothing refers to the request bytes any more */
    slot_frame_release(p);
  if (over_marks(c) && !(c->flags & RT_CONN_PAUSED)) {
    c->flags |= RT_CONN_PAUSED;
    count(s, RT_STAT_read_paused, 1);
    uv_read_stop(&c->h.stream);
  }
  conn_flush(c);
}

/* The header is whole: check it before allocating anything for the body. */
static void header_complete(rt_conn_t *c) {
  rt_server_t *s = c->server;
  rt_error_t err = {0};
  if (rt_frame_header_read(c->hdr, &c->fh, &err) != RT_EOK) {
    c->fh.request_id = 0; /* an unreadable header has no request id */
    conn_refuse(c, RT_EPROTOCOL, err.msg, RT_STAT_closed_protocol);
    return;
  }
  uint64_t body = (uint64_t)c->fh.meta_len + c->fh.data_len;
  if (c->fh.data_len > UINT64_MAX - c->fh.meta_len ||
      body > s->cfg.max_frame_bytes) {
    char msg[200];
    snprintf(msg, sizeof(msg),
             "a frame of %llu bytes is over this daemon's limit of %llu "
             "(--max-frame-bytes): send fewer rays per request",
             (unsigned long long)(body < c->fh.data_len ? UINT64_MAX : body),
             (unsigned long long)s->cfg.max_frame_bytes);
    conn_refuse(c, RT_ETOO_LARGE, msg, RT_STAT_limit_frame_bytes);
    return;
  }
  if (c->fh.meta_len > RT_MAX_META_BYTES) {
    char msg[160];
    snprintf(msg, sizeof(msg),
             "a meta message of %u bytes is over the limit of %u: bulk "
             "arrays go in the data section",
             c->fh.meta_len, RT_MAX_META_BYTES);
    conn_refuse(c, RT_EPROTOCOL, msg, RT_STAT_closed_protocol);
    return;
  }
  /* The data starts 64-byte aligned, for the device to read in place. */
  c->data_off = (c->fh.meta_len + 63u) & ~(size_t)63u;
  if (c->fh.data_len > SIZE_MAX - c->data_off - 64) {
    conn_refuse(c, RT_ETOO_LARGE,
                "a frame this large cannot be held in memory: send fewer "
                "rays per request",
                RT_STAT_limit_frame_bytes);
    return;
  }
  size_t bytes = c->data_off + c->fh.data_len + 1;
  if (bytes > s->cfg.max_buffered_bytes - s->buffered) {
    char msg[240];
    snprintf(msg, sizeof(msg),
             "the daemon already holds %llu bytes of requests (of %llu, "
             "--max-buffered-bytes): retry later or send to another daemon",
             (unsigned long long)s->buffered,
             (unsigned long long)s->cfg.max_buffered_bytes);
    conn_refuse(c, RT_EBUSY, msg, RT_STAT_limit_buffered);
    return;
  }
  c->body_len = body;
  c->body_got = 0;
  void *mem = NULL;
  if (posix_memalign(&mem, 64, bytes) != 0)
    mem = NULL;
  c->frame = mem;
  if (mem != NULL) {
    c->frame_bytes = bytes;
    s->buffered += bytes;
  }
  if (c->frame == NULL) {
    conn_refuse(c, RT_EOUT_OF_MEMORY, "out of memory for the frame",
                RT_STAT_closed_protocol);
    return;
  }
  if (body == 0)
    frame_complete(c);
}

static void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
  (void)suggested;
  rt_conn_t *c = h->data;
  if (c->hdr_got < RT_FRAME_HEADER_SIZE || c->frame == NULL) {
    *buf = uv_buf_init((char *)c->hdr + c->hdr_got,
                       (unsigned)(RT_FRAME_HEADER_SIZE - c->hdr_got));
    return;
  }
  /* Read the body straight into place: meta first, then the data. */
  uint64_t at = c->body_got, left;
  char *dst;
  if (at < c->fh.meta_len) {
    dst = (char *)c->frame + at;
    left = c->fh.meta_len - at;
  } else {
    dst = (char *)c->frame + c->data_off + (at - c->fh.meta_len);
    left = c->body_len - at;
  }
  if (left > (1u << 30))
    left = 1u << 30;
  *buf = uv_buf_init(dst, (unsigned)left);
}

static void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf) {
  (void)buf;
  rt_conn_t *c = st->data;
  if (nread == 0)
    return;
  if (nread < 0) {
    /* The client is done sending. Answer what it asked, then close. */
    uv_read_stop(st);
    conn_frame_release(c);
    c->hdr_got = 0;
    c->read_progress_ns = 0;
    c->flags |= RT_CONN_FAREWELL | RT_CONN_EOF;
    if (nread != UV_EOF)
      conn_close(c); /* a reset: nobody is left to read answers */
    else
      conn_close_if_farewell_done(c);
    return;
  }
  uint64_t now = uv_hrtime();
  count(c->server, RT_STAT_bytes_in, (uint64_t)nread);
  c->last_activity_ns = now;
  c->read_progress_ns = now;
  if (c->hdr_got < RT_FRAME_HEADER_SIZE) {
    c->hdr_got += (size_t)nread;
    if (c->hdr_got == RT_FRAME_HEADER_SIZE)
      header_complete(c);
    return;
  }
  c->body_got += (uint64_t)nread;
  if (c->body_got == c->body_len)
    frame_complete(c);
}

static void on_close(uv_handle_t *h) {
  rt_conn_t *c = h->data;
  rt_server_t *s = c->server;
  c->flags |= RT_CONN_CLOSED;
  if (c->prev)
    c->prev->next = c->next;
  else
    s->conns = c->next;
  if (c->next)
    c->next->prev = c->prev;
  s->n_conns--;
  count(s, RT_STAT_connections_closed, 1);
  /* Answers still queued go with the connection; builds on the device
   * finish and are dropped in rt_conn_job_done. */
  rt_pending_t *p = c->head, *keep = NULL, *keep_tail = NULL;
  c->head = c->tail = NULL;
  c->refs++; /* hold c while freeing slots */
  while (p) {
    rt_pending_t *next = p->next;
    p->next = NULL;
    if (p->ready) {
      c->n_pending--;
      slot_free(p);
    } else {
      if (keep_tail)
        keep_tail->next = p;
      else
        keep = p;
      keep_tail = p;
    }
    p = next;
  }
  c->head = keep;
  c->tail = keep_tail;
  c->refs--;
  conn_free_if_done(c);
}

static void conn_close(rt_conn_t *c) {
  if (c->flags & RT_CONN_CLOSING)
    return;
  c->flags |= RT_CONN_CLOSING;
  uv_read_stop(&c->h.stream);
  uv_close(&c->h.handle, on_close);
}

/* Where a connection goes that cannot get an rt_conn_t: libuv stops
 * watching a listener until its pending connection is accepted, so even
 * then it must be accepted, and is closed at once. One at a time. */
static union {
  uv_pipe_t pipe;
  uv_tcp_t tcp;
  uv_handle_t handle;
} spare;
static int spare_busy;

static void on_spare_close(uv_handle_t *h) {
  (void)h;
  spare_busy = 0;
}

static void refuse_without_memory(rt_server_t *s, uv_stream_t *listener) {
  if (spare_busy)
    return;
  int r = listener == (uv_stream_t *)&s->unix_listener
              ? uv_pipe_init(s->loop, &spare.pipe, 0)
              : uv_tcp_init(s->loop, &spare.tcp);
  if (r < 0)
    return;
  spare_busy = 1;
  uv_accept(listener, (uv_stream_t *)&spare.handle);
  uv_close(&spare.handle, on_spare_close);
  rt_log(RT_LOG_ERROR, "out of memory for a connection: closed it");
}

void rt_conn_accept(rt_server_t *s, uv_stream_t *listener) {
  rt_conn_t *c = calloc(1, sizeof(*c));
  if (c == NULL) {
    refuse_without_memory(s, listener);
    return;
  }
  c->server = s;
  int r = listener == (uv_stream_t *)&s->unix_listener
              ? uv_pipe_init(s->loop, &c->h.pipe, 0)
              : uv_tcp_init(s->loop, &c->h.tcp);
  if (r < 0) {
    free(c);
    refuse_without_memory(s, listener);
    return;
  }
  c->h.handle.data = c;
  c->next = s->conns;
  if (s->conns)
    s->conns->prev = c;
  s->conns = c;
  s->n_conns++;
  s->live_conns++;
  c->last_activity_ns = uv_hrtime();
  if (uv_accept(listener, &c->h.stream) < 0) {
    conn_close(c);
    return;
  }
  count(s, RT_STAT_connections_accepted, 1);
  rt_log(RT_LOG_DEBUG, "connection accepted (%u open)", s->n_conns);
  if (listener != (uv_stream_t *)&s->unix_listener)
    uv_tcp_nodelay(&c->h.tcp, 1);
  if (s->n_conns > s->cfg.max_connections) {
    char msg[160];
    snprintf(msg, sizeof(msg),
             "too many connections (%u, --max-connections): close idle ones "
             "or retry later",
             s->cfg.max_connections);
    conn_refuse(c, RT_EBUSY, msg, RT_STAT_limit_connections);
    return;
  }
  uv_read_start(&c->h.stream, on_alloc, on_read);
}

void rt_conn_job_done(rt_queue_t *q, rt_job_t *job) {
  (void)q;
  rt_pending_t *p = job->owner;
  rt_conn_t *c = p->conn;
  rt_server_t *s = c->server;
  slot_frame_release(p); /* the rays are no longer needed */
  if (c->flags & RT_CONN_CLOSING) {
    count(s, RT_STAT_clients_gone, 1);
    slot_unlink(c, p);
    slot_free(p);
    return;
  }
  if (job->rc == RT_EOK) {
    double server_s = (double)(uv_hrtime() - p->received_ns) / 1e9;
    rt_error_t err;
    if (rt_proto_encode_tree(&job->tree, p->request_id, server_s, &p->enc,
                             &err) != RT_EOK)
      slot_error(p, RT_EOUT_OF_MEMORY, err.msg);
    else {
      p->ready = 1;
      count(s, RT_STAT_builds, 1);
      count(s, RT_STAT_rays, job->tree.n_rays);
    }
  } else {
    rt_log(job->rc == RT_EDEVICE_ERROR ? RT_LOG_ERROR : RT_LOG_DEBUG,
           "build refused: %s: %s", rt_code_name(job->rc), job->err.msg);
    slot_error(p, job->rc, job->err.msg);
  }
  conn_flush(c);
  conn_resume_if_below(c);
  rt_server_maybe_finish(s);
}

void rt_conn_check_timeouts(rt_server_t *s, uint64_t now) {
  const uint64_t idle = (uint64_t)(s->cfg.idle_timeout_s * 1e9);
  const uint64_t slow = (uint64_t)(s->cfg.slow_timeout_s * 1e9);
  const double drain_s = s->cfg.slow_timeout_s < RT_DRAIN_MAX_S
                             ? s->cfg.slow_timeout_s
                             : RT_DRAIN_MAX_S;
  const uint64_t drain = (uint64_t)(drain_s * 1e9);
  for (rt_conn_t *c = s->conns, *next; c; c = next) {
    next = c->next;
    if (c->flags & RT_CONN_CLOSING)
      continue;
    if (c->flags & RT_CONN_DRAIN) {
      if (now - c->drain_since_ns > drain)
        conn_close(c);
      continue;
    }
    /* The client reads its answers as long as the unwritten bytes shrink
     * or whole answers complete (on_write). */
    size_t queued = c->h.stream.write_queue_size;
    if (queued < c->last_queue_size || (queued && !c->last_queue_size))
      c->write_progress_ns = now;
    c->last_queue_size = queued;
    int mid_frame = c->hdr_got > 0 && !(c->flags & RT_CONN_FAREWELL);
    int stuck_reading = mid_frame && now - c->read_progress_ns > slow;
    int stuck_writing = queued > 0 && now - c->write_progress_ns > slow;
    if (stuck_reading || stuck_writing) {
      count(s, RT_STAT_closed_slow, 1);
      rt_log(RT_LOG_WARN,
             "closing a connection stuck %s for %.1f s "
             "(--slow-timeout)",
             stuck_reading ? "mid-frame" : "not reading its answers",
             s->cfg.slow_timeout_s);
      conn_close(c);
    } else if (!mid_frame && !queued && c->n_pending == 0 && c->refs == 0 &&
               now - c->last_activity_ns > idle) {
      count(s, RT_STAT_closed_idle, 1);
      conn_close(c);
    }
  }
}

void rt_conn_begin_shutdown(rt_server_t *s) {
  for (rt_conn_t *c = s->conns, *next; c; c = next) {
    next = c->next;
    if (c->flags & RT_CONN_CLOSING)
      continue;
    uv_read_stop(&c->h.stream);
    conn_frame_release(c); /* a frame not yet whole was never accepted */
    c->hdr_got = 0;
    c->flags |= RT_CONN_FAREWELL;
    conn_close_if_farewell_done(c);
  }
}
