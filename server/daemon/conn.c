/* Connections: reading frames straight into their final buffers, answering
 * in request order, backpressure and timeouts (docs/PROTOCOL.md). What a
 * frame means is dispatch.c's. Handlers never free a connection: they close
 * it, and memory goes when the close callback has run and no answer slot
 * refers to it any more. The one call upward is s->on_settled. */
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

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
/* Closes the descriptor held for the frame being read, if any: it came
 * with a frame that is dropped. */
static void frame_fd_close(rt_conn_t *c) {
  if (c->frame_fd >= 0) {
    close(c->frame_fd);
    c->server->held_fds--;
  }
  c->frame_fd = -1;
}

static void conn_frame_release(rt_conn_t *c) {
  frame_fd_close(c);
  c->frame_fd_errno = 0;
  c->frame_fds = 0;
  free(c->frame);
  c->frame = NULL;
  c->data_off = 0;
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
    rt_regions_clear(&c->regions); /* no build refers to any now */
    free(c);
    s->live_conns--;
    s->on_settled(s);
  }
}

/* Counts bytes as what p owes its client (--max-queued-output per
 * connection, --max-output-bytes over all), plus the slot itself: a
 * pipelined Ping's answer is 30 bytes but its slot far more, so a flood of
 * them must reach the mark too. */
static void slot_charge(rt_pending_t *p, uint64_t bytes) {
  rt_conn_t *c = p->conn;
  int owed_before = c->owed_out > 0;
  c->owed_out += bytes - p->owed;
  c->server->owed_out += bytes - p->owed;
  c->server->n_owing += (c->owed_out > 0) - owed_before;
  p->owed = bytes;
}

/* The answer bytes c may owe before its reading stops: --max-queued-output,
 * and no more than an even share, among the connections that owe answers
 * (c counted), of --max-output-bytes less the reserve that dispatch.c keeps
 * for connections that owe nothing. So clients that never read hold at most their shares,
 * however many they are, and a well-behaved one still gets served. */
static uint64_t owed_share(const rt_conn_t *c) {
  const rt_server_t *s = c->server;
  uint64_t max = s->cfg.max_output_bytes;
  uint64_t pool = max - max / RT_OUTPUT_RESERVE_PART;
  uint64_t owing = s->n_owing + (c->owed_out == 0);
  uint64_t share = pool / owing;
  return share < s->cfg.max_queued_output ? share : s->cfg.max_queued_output;
}

static void slot_owe(rt_pending_t *p, uint64_t bytes) {
  slot_charge(p, sizeof(rt_pending_t) + bytes);
}

static uint64_t encoded_bytes(const rt_encoded_t *enc) {
  return enc->head ? enc->head_len + enc->data_len : 0;
}

/* Releases an answer slot that is no longer in the connection's queue. */
static void slot_free(rt_pending_t *p) {
  rt_conn_t *c = p->conn;
  slot_charge(p, 0);
  rt_answer_free(&p->a);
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
  p->a.request_id = request_id;
  p->received_ns = uv_hrtime();
  p->a.job.owner = p;
  c->refs++;
  if (c->tail)
    c->tail->next = p;
  else
    c->head = p;
  c->tail = p;
  c->n_pending++;
  return p;
}

/* Answers with err and closes after it: the framing is lost. */
static void conn_refuse(rt_conn_t *c, const rt_error_t *err,
                        rt_stat_id_t why) {
  count(c->server, why, 1);
  rt_log(RT_LOG_WARN, "closing a connection: %s: %s", rt_code_name(err->code),
         err->msg);
  conn_frame_release(c); /* a frame not yet whole is dropped */
  c->hdr_got = 0;
  rt_pending_t *p = slot_new(c, c->fh.request_id);
  if (p != NULL) {
    rt_answer_error(&c->server->dispatch, &p->a, err->code, err->msg);
    slot_owe(p, encoded_bytes(&p->a.enc));
  }
  c->flags |= RT_CONN_FAREWELL;
  uv_read_stop(&c->h.stream);
  conn_flush(c);
}

/* Reading stops while the connection owes --max-inflight answers, or its
 * share of answer bytes being built or not yet written (owed_share). An
 * answer is owed until its write completes (refs), not just until it is
 * handed to uv_write: libuv's write queue is memory too. */
static int over_marks(const rt_conn_t *c) {
  return c->refs >= c->server->cfg.max_inflight ||
         (c->owed_out > 0 && c->owed_out >= owed_share(c));
}

static void on_taker_close(uv_handle_t *h) { free(h->data); }

/* Takes the descriptors libuv received with the bytes just read (an ipc
 * pipe collects them); they belong to the frame being read: the first is
 * kept for it, the others closed and counted. libuv hands a descriptor
 * over only through uv_accept onto a handle, so it goes through a pipe
 * handle that is closed at once, keeping a duplicate. Called while the
 * connection is reading: uv_accept restarts the read watcher. */
static void conn_take_fds(rt_conn_t *c) {
  while (c->is_unix && uv_pipe_pending_count(&c->h.pipe) > 0) {
    uv_pipe_t *t = malloc(sizeof(*t));
    if (t == NULL || uv_pipe_init(c->server->loop, t, 0) < 0) {
      free(t);
      return; /* libuv closes what is left with the connection */
    }
    t->data = t;
    uv_os_fd_t fd = -1;
    int dup_fd = -1, dup_errno = 0;
    if (uv_accept(&c->h.stream, (uv_stream_t *)t) == 0 &&
        uv_fileno((uv_handle_t *)t, &fd) == 0 &&
        (dup_fd = fcntl(fd, F_DUPFD_CLOEXEC, 0)) < 0)
      dup_errno = errno; /* the daemon's own limit, not the client's fault */
    uv_close((uv_handle_t *)t, on_taker_close);
    c->frame_fds++;
    if (c->frame_fd < 0 && c->frame_fds == 1) {
      c->frame_fd = dup_fd;
      c->frame_fd_errno = dup_errno;
      c->server->held_fds += dup_fd >= 0;
    } else if (dup_fd >= 0)
      close(dup_fd);
  }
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
  rt_conn_t *c = st->data;
  conn_take_fds(c);
  frame_fd_close(c);
  c->frame_fds = 0;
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

/* Says goodbye to a connection owing no answers: shuts our side, drains.
 * One refused over a cap is closed at once: it sent nothing we read, and a
 * flood of them must not hold descriptors for the drain. */
static void conn_close_if_farewell_done(rt_conn_t *c) {
  if (!(c->flags & RT_CONN_FAREWELL) || c->head != NULL ||
      c->h.stream.write_queue_size != 0 || c->refs != 0 ||
      (c->flags & (RT_CONN_CLOSING | RT_CONN_DRAIN)) ||
      c->shutdown.data != NULL)
    return;
  if (c->flags & RT_CONN_REFUSED) {
    conn_close(c);
    return;
  }
  c->shutdown.data = c;
  if (uv_shutdown(&c->shutdown, &c->h.stream, on_shutdown) < 0)
    conn_close(c);
}

static void on_write(uv_write_t *req, int status) {
  rt_pending_t *p = req->data;
  rt_conn_t *c = p->conn;
  c->last_activity_ns = uv_hrtime();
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

/* Fills bufs (1 + n_parts) with the answer; returns its size in bytes.
 * uv_buf_t holds a size_t on Unix: set it directly, since uv_buf_init
 * would cut an array over 4 GiB to 32 bits. */
static uint64_t answer_bufs(const rt_encoded_t *enc, uv_buf_t *bufs) {
  bufs[0].base = (char *)enc->head;
  bufs[0].len = enc->head_len;
  uint64_t bytes = enc->head_len;
  for (int i = 0; i < enc->n_parts; i++) {
    bufs[i + 1].base = (char *)enc->part[i].base;
    bufs[i + 1].len = enc->part[i].len;
    bytes += enc->part[i].len;
  }
  return bytes;
}

/* Answer bytes the kernel has taken so far: those handed to uv_write less
 * those libuv still queues. Unlike completed writes this moves while one
 * large answer is being read, so a steady reader of a 20 MB answer is seen
 * reading. */
static uint64_t bytes_sent(const rt_conn_t *c) {
  return c->bytes_queued - c->h.stream.write_queue_size;
}

/* Writes every ready answer at the head of the queue, in order. */
static void conn_flush(rt_conn_t *c) {
  rt_server_t *s = c->server;
  while (c->head && c->head->a.ready && !(c->flags & RT_CONN_CLOSING)) {
    rt_pending_t *p = c->head;
    c->head = p->next;
    if (c->head == NULL)
      c->tail = NULL;
    c->n_pending--;
    if (p->a.enc.head == NULL) { /* could not even encode an error */
      slot_free(p);
      conn_close(c);
      return;
    }
    uv_buf_t bufs[RT_MAX_PARTS + 1];
    uint64_t bytes = answer_bufs(&p->a.enc, bufs);
    p->write.data = p;
    if (c->h.stream.write_queue_size == 0) {
      c->write_mark_ns = uv_hrtime();
      c->write_mark_bytes = bytes_sent(c);
    }
    int r = uv_write(&p->write, &c->h.stream, bufs,
                     (unsigned)p->a.enc.n_parts + 1, on_write);
    if (r == 0)
      c->bytes_queued += bytes;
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

/* The open-file limit leaves room for fewer than RT_FDS_SLACK more
 * descriptors beside the connections and the descriptors frames hold: a
 * descriptor sent now may be dropped by the kernel (recvmsg's MSG_CTRUNC,
 * which libuv does not report). */
#define RT_FDS_SLACK 8u

static int fds_short(const rt_server_t *s) {
  return s->fd_room > 0 && s->n_conns + s->held_fds + RT_FDS_SLACK > s->fd_room;
}

/* A whole frame is in c->frame: turn it into an answer slot. */
static void frame_complete(rt_conn_t *c) {
  rt_server_t *s = c->server;
  rt_pending_t *p = slot_new(c, c->fh.request_id);
  c->hdr_got = 0;
  c->read_progress_ns = 0;
  if (p == NULL) {
    s->stats.counter[RT_STAT_requests]++;
    conn_frame_release(c);
    conn_close(c);
    return;
  }
  /* The request's bytes pass to its answer slot. */
  p->frame = c->frame;
  p->frame_bytes = c->frame_bytes;
  c->frame = NULL;
  c->frame_bytes = 0;
  s->dispatch.stopping = s->stopping;
  s->dispatch.connections = s->n_conns;
  s->dispatch.output_held = s->owed_out;
  s->dispatch.conn_owed = c->owed_out; /* before this frame's answer */
  s->dispatch.owing = s->n_owing + (c->owed_out == 0);
  s->dispatch.is_unix = c->is_unix;
  s->dispatch.regions = &c->regions;
  s->dispatch.fd = c->frame_fd; /* the handler's to close, from now on */
  s->dispatch.fd_errno = c->frame_fd_errno;
  s->dispatch.n_fds = c->frame_fds;
  s->dispatch.fds_short = fds_short(s);
  s->held_fds -= c->frame_fd >= 0;
  c->frame_fd = -1;
  c->frame_fd_errno = 0;
  c->frame_fds = 0;
  rt_dispatch_frame(&s->dispatch, &c->fh, p->frame, p->frame + c->data_off,
                    &p->a);
  if (s->dispatch.n_fds > 0 && s->dispatch.fd >= 0) /* none was taken */
    close(s->dispatch.fd);
  s->dispatch.fd = -1;
  s->dispatch.fd_errno = 0;
  s->dispatch.n_fds = 0;
  if (p->a.ready) /* nothing refers to the request bytes any more */
    slot_frame_release(p);
  slot_owe(p, p->a.ready ? encoded_bytes(&p->a.enc) : p->a.est_out);
  if (over_marks(c) && !(c->flags & RT_CONN_PAUSED)) {
    c->flags |= RT_CONN_PAUSED;
    count(s, RT_STAT_read_paused, 1);
    uv_read_stop(&c->h.stream);
  }
  conn_flush(c);
}

/* Checks a whole header before anything is allocated for its body: 0, or
 * -1 with err and the counter of the refusal. */
static int header_check(rt_conn_t *c, rt_error_t *err, rt_stat_id_t *why) {
  rt_server_t *s = c->server;
  *why = RT_STAT_closed_protocol;
  if (rt_frame_header_read(c->hdr, &c->fh, err) != RT_EOK) {
    c->fh.request_id = 0; /* an unreadable header has no request id */
    return -1;
  }
  uint64_t body = (uint64_t)c->fh.meta_len + c->fh.data_len;
  int wraps = c->fh.data_len > UINT64_MAX - c->fh.meta_len;
  *why = RT_STAT_limit_frame_bytes;
  if (wraps || body > s->cfg.max_frame_bytes) {
    rt_set_error(err, RT_ETOO_LARGE,
                 "a frame of %llu bytes is over this daemon's limit of %llu "
                 "(--max-frame-bytes): send fewer rays per request",
                 (unsigned long long)(wraps ? UINT64_MAX : body),
                 (unsigned long long)s->cfg.max_frame_bytes);
    return -1;
  }
  *why = RT_STAT_closed_protocol;
  if (c->fh.meta_len > RT_MAX_META_BYTES) {
    rt_set_error(err, RT_EPROTOCOL,
                 "a meta message of %u bytes is over the limit of %u: bulk "
                 "arrays go in the data section",
                 c->fh.meta_len, RT_MAX_META_BYTES);
    return -1;
  }
  *why = RT_STAT_limit_frame_bytes;
  if (c->fh.data_len > SIZE_MAX - (size_t)c->fh.meta_len - 128) {
    rt_set_error(err, RT_ETOO_LARGE,
                 "a frame this large cannot be held in memory: send fewer "
                 "rays per request");
    return -1;
  }
  c->body_len = body;
  return 0;
}

/* Where the data starts in a frame buffer at `frame`: after the meta, at
 * the next 64-byte boundary in memory, for the device to read in place. */
static size_t data_offset(const uint8_t *frame, uint32_t meta_len) {
  uintptr_t at = (uintptr_t)frame + meta_len;
  return (size_t)(((at + 63) & ~(uintptr_t)63) - (uintptr_t)frame);
}

/* The most a frame's buffer needs: meta, alignment, data, one spare. */
static size_t frame_full_bytes(const rt_conn_t *c) {
  return (size_t)c->fh.meta_len + 63 + (size_t)c->fh.data_len + 1;
}

/* Grows the frame buffer to `bytes` (its first allocation when there is
 * none), within --max-buffered-bytes. Only bytes that are allocated are
 * charged, and a buffer at most doubles, so a frame holds no more than
 * twice what its client really sent (issue 12, fault 2). 0, or -1 after
 * refusing the connection. */
static int frame_reserve(rt_conn_t *c, size_t bytes) {
  rt_server_t *s = c->server;
  rt_error_t err;
  size_t extra = bytes - c->frame_bytes;
  if (extra > s->cfg.max_buffered_bytes - s->buffered) {
    rt_set_error(&err, RT_EBUSY,
                 "the daemon already holds %llu bytes of requests (of %llu, "
                 "--max-buffered-bytes): retry later or send to another "
                 "daemon",
                 (unsigned long long)s->buffered,
                 (unsigned long long)s->cfg.max_buffered_bytes);
    conn_refuse(c, &err, RT_STAT_limit_buffered);
    return -1;
  }
  size_t old_off = c->data_off;
  uint8_t *mem = realloc(c->frame, bytes);
  if (mem == NULL) {
    rt_set_error(&err, RT_EOUT_OF_MEMORY,
                 "out of memory for a frame of %zu bytes: send fewer rays "
                 "per request",
                 frame_full_bytes(c));
    conn_refuse(c, &err, RT_STAT_closed_protocol);
    return -1;
  }
  /* realloc keeps the bytes but not the alignment: move the data read so
   * far to the new boundary. */
  c->data_off = data_offset(mem, c->fh.meta_len);
  uint64_t data_got =
      c->body_got > c->fh.meta_len ? c->body_got - c->fh.meta_len : 0;
  if (c->frame != NULL && c->data_off != old_off && data_got > 0)
    memmove(mem + c->data_off, mem + old_off, (size_t)data_got);
  c->frame = mem;
  s->buffered += extra;
  c->frame_bytes = bytes;
  return 0;
}

/* Room for the next bytes of the body: grows the buffer when it is full. */
static int frame_room(rt_conn_t *c) {
  uint64_t data_got =
      c->body_got > c->fh.meta_len ? c->body_got - c->fh.meta_len : 0;
  if (c->body_got < c->body_len &&
      c->data_off + data_got >= c->frame_bytes - 1) {
    size_t full = frame_full_bytes(c), next = 2 * c->frame_bytes;
    return frame_reserve(c, next < full ? next : full);
  }
  return 0;
}

/* The first chunk of a frame's buffer, before its client has sent more. */
#define RT_FRAME_FIRST_CHUNK (64u << 10)

/* The header is whole: check it, set the frame's deadline, then allocate
 * the first part of its body. */
static void header_complete(rt_conn_t *c) {
  rt_server_t *s = c->server;
  rt_error_t err = {0};
  rt_stat_id_t why;
  if (header_check(c, &err, &why) < 0) {
    conn_refuse(c, &err, why);
    return;
  }
  /* A whole frame within --frame-timeout of its first byte, plus its size
   * at --min-frame-rate: a trickle cannot hold a slot for ever. */
  double allowed = s->cfg.frame_timeout +
                   (double)c->body_len / (double)s->cfg.min_frame_rate;
  c->frame_deadline_ns = c->frame_start_ns + (uint64_t)(allowed * 1e9);
  c->body_got = 0;
  size_t full = frame_full_bytes(c);
  size_t first = (size_t)c->fh.meta_len + 64 + RT_FRAME_FIRST_CHUNK;
  if (frame_reserve(c, first < full ? first : full) < 0)
    return;
  if (c->body_len == 0)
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
  /* Read the body straight into place: meta first, then the data, up to
   * what the buffer holds so far (frame_room grows it). */
  uint64_t at = c->body_got, left;
  char *dst;
  if (at < c->fh.meta_len) {
    dst = (char *)c->frame + at;
    left = c->fh.meta_len - at;
  } else {
    uint64_t data_at = at - c->fh.meta_len;
    dst = (char *)c->frame + c->data_off + data_at;
    left = c->body_len - at;
    uint64_t room = c->frame_bytes - 1 - c->data_off - data_at;
    if (left > room)
      left = room;
  }
  if (left > (1u << 30))
    left = 1u << 30;
  *buf = uv_buf_init(dst, (unsigned)left);
}

/* The client is done sending (EOF), or the connection broke. */
static void on_read_end(rt_conn_t *c, ssize_t nread) {
  uv_read_stop(&c->h.stream);
  conn_frame_release(c);
  c->hdr_got = 0;
  c->read_progress_ns = 0;
  c->flags |= RT_CONN_FAREWELL | RT_CONN_EOF;
  if (nread != UV_EOF)
    conn_close(c); /* a reset: nobody is left to read answers */
  else
    conn_close_if_farewell_done(c); /* answer what it asked, then close */
}

static void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf) {
  (void)buf;
  rt_conn_t *c = st->data;
  if (nread == 0)
    return;
  if (nread < 0) {
    on_read_end(c, nread);
    return;
  }
  conn_take_fds(c); /* before anything that may stop reading */
  uint64_t now = uv_hrtime();
  count(c->server, RT_STAT_bytes_in, (uint64_t)nread);
  c->last_activity_ns = now;
  c->read_progress_ns = now;
  if (c->hdr_got < RT_FRAME_HEADER_SIZE) {
    if (c->hdr_got == 0) {
      c->frame_start_ns = now;
      c->frame_deadline_ns =
          now + (uint64_t)(c->server->cfg.frame_timeout * 1e9);
    }
    c->hdr_got += (size_t)nread;
    if (c->hdr_got == RT_FRAME_HEADER_SIZE)
      header_complete(c);
    return;
  }
  c->body_got += (uint64_t)nread;
  if (c->body_got == c->body_len)
    frame_complete(c);
  else
    frame_room(c);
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
  if (c->flags & RT_CONN_REFUSED)
    s->n_refused--;
  count(s, RT_STAT_connections_closed, 1);
  /* Answers still queued go with the connection, and so do builds still
   * waiting for the device: nobody will read them. The one running
   * finishes and is dropped in rt_conn_job_done. */
  rt_pending_t *p = c->head, *keep = NULL, *keep_tail = NULL;
  c->head = c->tail = NULL;
  c->refs++; /* hold c while freeing slots */
  while (p) {
    rt_pending_t *next = p->next;
    p->next = NULL;
    int unrun = !p->a.ready && rt_queue_cancel(&s->queue, &p->a.job) == 0;
    if (unrun)
      rt_dispatch_job_cancelled(&s->dispatch, &p->a);
    if (p->a.ready || unrun) {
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
  /* Its builds still running write nothing more into its regions. */
  for (rt_pending_t *p = c->head; p != NULL; p = p->next)
    if (p->a.region != NULL)
      atomic_store(&p->a.job.abandoned, 1);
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

static void refuse_without_memory(rt_server_t *s, uv_stream_t *listener,
                                  int is_unix) {
  if (spare_busy)
    return;
  int r = is_unix ? uv_pipe_init(s->loop, &spare.pipe, 0)
                  : uv_tcp_init(s->loop, &spare.tcp);
  if (r < 0)
    return;
  spare_busy = 1;
  uv_accept(listener, (uv_stream_t *)&spare.handle);
  uv_close(&spare.handle, on_spare_close);
  rt_log(RT_LOG_ERROR, "out of memory for a connection: closed it");
}

/* A refusal for a connection over its peer's cap, or 0 when it may stay:
 * --max-connections-per-uid or -per-ip. Connections refused and still
 * writing their Error count toward no cap, or a flood of them from one
 * user would lock every other user out. */
static int over_peer_cap(rt_conn_t *c, rt_error_t *err, rt_stat_id_t *why) {
  rt_server_t *s = c->server;
  unsigned cap = c->peer.kind == RT_PEER_UID ? s->cfg.max_connections_per_uid
                                             : s->cfg.max_connections_per_ip;
  if (cap == 0 || c->peer.kind == RT_PEER_NONE)
    return 0;
  unsigned same = 0;
  for (const rt_conn_t *o = s->conns; o; o = o->next)
    same += !(o->flags & (RT_CONN_CLOSING | RT_CONN_REFUSED)) &&
            rt_peer_same(&o->peer, &c->peer);
  *why = RT_STAT_limit_peer;
  if (same <= cap)
    return 0;
  if (c->peer.kind == RT_PEER_UID)
    return rt_set_error(err, RT_EBUSY,
                        "too many connections from user id %u (%u, "
                        "--max-connections-per-uid): close idle ones or "
                        "retry later",
                        c->peer.uid, cap);
  return rt_set_error(err, RT_EBUSY,
                      "too many connections from this address (%u, "
                      "--max-connections-per-ip): close idle ones or retry "
                      "later",
                      cap);
}

/* A refusal for a connection over a cap, or 0 when it may stay: its
 * peer's cap first (so one peer's flood is refused by its own cap), then
 * --max-connections and the open-file limit. */
static int over_caps(rt_conn_t *c, rt_error_t *err, rt_stat_id_t *why) {
  rt_server_t *s = c->server;
  if (over_peer_cap(c, err, why))
    return -1;
  *why = RT_STAT_limit_connections;
  if (s->n_conns - s->n_refused > s->cfg.max_connections)
    return rt_set_error(err, RT_EBUSY,
                        "too many connections (%u, --max-connections): close "
                        "idle ones or retry later",
                        s->cfg.max_connections);
  *why = RT_STAT_accept_failed;
  if (s->fd_room > 0 && s->n_conns + s->held_fds > s->fd_room)
    return rt_set_error(err, RT_EBUSY,
                        "out of file descriptors: the open-file limit allows "
                        "about %u connections: raise it (ulimit -n, "
                        "LimitNOFILE=) or lower --max-connections",
                        s->fd_room);
  return 0;
}

void rt_conn_accept(rt_server_t *s, uv_stream_t *listener, int is_unix) {
  rt_conn_t *c = calloc(1, sizeof(*c));
  if (c == NULL) {
    refuse_without_memory(s, listener, is_unix);
    return;
  }
  c->server = s;
  c->is_unix = is_unix;
  c->frame_fd = -1;
  c->regions.buffered = &s->buffered;
  c->regions.loop = s->loop;
  /* ipc = 1: libuv reads with recvmsg and collects descriptors sent with
   * the bytes (the byte stream itself is the same). */
  int r = is_unix ? uv_pipe_init(s->loop, &c->h.pipe, 1)
                  : uv_tcp_init(s->loop, &c->h.tcp);
  if (r < 0) {
    free(c);
    refuse_without_memory(s, listener, is_unix);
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
  if (!is_unix)
    uv_tcp_nodelay(&c->h.tcp, 1);
  rt_peer_identify(&c->peer, &c->h.stream, is_unix);
  rt_error_t err;
  rt_stat_id_t why;
  if (over_caps(c, &err, &why)) {
    c->flags |= RT_CONN_REFUSED;
    s->n_refused++;
    conn_refuse(c, &err, why);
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
    s->dispatch.work_held -= p->a.est_work;
    count(s, RT_STAT_clients_gone, 1);
    slot_unlink(c, p);
    slot_free(p);
    return;
  }
  rt_dispatch_job_done(&s->dispatch, &p->a,
                       (double)(uv_hrtime() - p->received_ns) / 1e9);
  slot_owe(p, encoded_bytes(&p->a.enc));
  conn_flush(c);
  conn_resume_if_below(c);
  s->on_settled(s);
}

unsigned rt_conn_owed(const rt_server_t *s) {
  unsigned owed = 0;
  for (const rt_conn_t *c = s->conns; c; c = c->next)
    owed += c->refs;
  return owed;
}

/* Past --frame-timeout, a frame's body must have come at --min-frame-rate
 * for the time beyond: the deadline alone trusts the declared length, so
 * a header declaring 300 MiB would buy a trickle five minutes. */
static int body_too_slow(const rt_conn_t *c, uint64_t now) {
  const rt_config_t *cfg = &c->server->cfg;
  if (c->hdr_got < RT_FRAME_HEADER_SIZE)
    return 0; /* the header's own deadline is --frame-timeout */
  double beyond = (double)(now - c->frame_start_ns) / 1e9 - cfg->frame_timeout;
  return beyond > 0 &&
         (double)c->body_got < beyond * (double)cfg->min_frame_rate;
}

/* Why a connection must close now, or NULL: stuck mid-frame, past its
 * frame's deadline, or not reading its answers. */
static const char *stuck(rt_conn_t *c, uint64_t now, uint64_t slow,
                         rt_stat_id_t *why) {
  /* While answers wait to be written, the client must read at least
   * --min-read-rate over each --slow-timeout: completing a write now and
   * then (a 4 KiB/s trickle against a flood of requests) is not enough. */
  size_t queued = c->h.stream.write_queue_size;
  if (queued == 0) {
    c->write_mark_ns = now;
    c->write_mark_bytes = bytes_sent(c);
  }
  int slow_reader = 0;
  if (queued > 0 && now - c->write_mark_ns > slow) {
    double secs = (double)(now - c->write_mark_ns) / 1e9;
    slow_reader = (double)(bytes_sent(c) - c->write_mark_bytes) <
                  secs * (double)c->server->cfg.min_read_rate;
    c->write_mark_ns = now;
    c->write_mark_bytes = bytes_sent(c);
  }
  int mid_frame = c->hdr_got > 0 && !(c->flags & RT_CONN_FAREWELL);
  *why = RT_STAT_closed_slow;
  if (mid_frame && now - c->read_progress_ns > slow)
    return "stuck mid-frame (--slow-timeout)";
  if (slow_reader)
    return "not reading its answers (--slow-timeout, --min-read-rate)";
  *why = RT_STAT_closed_frame_deadline;
  if (mid_frame && (now > c->frame_deadline_ns || body_too_slow(c, now)))
    return "sending a frame too slowly (--frame-timeout, --min-frame-rate)";
  return NULL;
}

/* How long a connection whose answers wait may take nothing of them while
 * the answer budget's reserve is in use, before it is closed to make room
 * (at most --slow-timeout). */
#define RT_STALL_EVICT_S 1.0

/* Notes when the kernel last took a byte of c's answers, or when it had
 * nothing waiting; returns 1 when it has had answers waiting and taken
 * nothing for longer than `stall` ns. */
static int stalled(rt_conn_t *c, uint64_t now, uint64_t stall) {
  uint64_t sent = bytes_sent(c);
  if (c->h.stream.write_queue_size == 0 || sent != c->sent_seen) {
    c->sent_seen = sent;
    c->sent_progress_ns = now;
    return 0;
  }
  return now - c->sent_progress_ns > stall;
}

/* The answers owed use the reserve of --max-output-bytes (dispatch.c), or
 * a request was refused for that budget since the last tick. */
static int output_short(rt_server_t *s) {
  uint64_t max = s->cfg.max_output_bytes;
  uint64_t refused = s->stats.counter[RT_STAT_limit_output];
  int refused_since = refused != s->output_refusals_seen;
  s->output_refusals_seen = refused;
  return refused_since || s->owed_out > max - max / RT_OUTPUT_RESERVE_PART;
}

void rt_conn_check_timeouts(rt_server_t *s, uint64_t now) {
  const uint64_t idle = (uint64_t)(s->cfg.idle_timeout * 1e9);
  const uint64_t slow = (uint64_t)(s->cfg.slow_timeout * 1e9);
  const double drain_s = s->cfg.slow_timeout < RT_DRAIN_MAX_S
                             ? s->cfg.slow_timeout
                             : RT_DRAIN_MAX_S;
  const uint64_t drain = (uint64_t)(drain_s * 1e9);
  const double stall_s = s->cfg.slow_timeout < RT_STALL_EVICT_S
                             ? s->cfg.slow_timeout
                             : RT_STALL_EVICT_S;
  const uint64_t stall = (uint64_t)(stall_s * 1e9);
  const int short_of_output = output_short(s);
  for (rt_conn_t *c = s->conns, *next; c; c = next) {
    next = c->next;
    if (c->flags & RT_CONN_CLOSING)
      continue;
    if (c->flags & RT_CONN_DRAIN) {
      if (now - c->drain_since_ns > drain)
        conn_close(c);
      continue;
    }
    rt_stat_id_t why;
    const char *reason = stuck(c, now, slow, &why);
    if (stalled(c, now, stall) && short_of_output && reason == NULL) {
      why = RT_STAT_closed_stalled;
      reason = "not reading its answers while the daemon's answer budget "
               "is short (--max-output-bytes)";
    }
    if (reason != NULL) {
      count(s, why, 1);
      rt_log(RT_LOG_WARN, "closing a connection %s", reason);
      conn_close(c);
    } else if (c->hdr_got == 0 && c->h.stream.write_queue_size == 0 &&
               c->n_pending == 0 && c->refs == 0 &&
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
