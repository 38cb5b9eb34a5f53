/* Connections, reading: each frame read straight into its final buffer,
 * its header checked before anything is allocated, its descriptors taken,
 * and the whole frame handed to dispatch.c with its request (conn.h). */
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "server/daemon/conn.h"
#include "server/daemon/log.h"

/* Frees the frame a connection is reading and returns its bytes to the
 * server's --max-buffered-bytes budget. */
/* Closes the descriptor held for the frame being read, if any: it came
 * with a frame that is dropped. */
void frame_fd_close(rt_conn_t *c) {
  if (c->frame_fd >= 0) {
    close(c->frame_fd);
    c->server->held_fds--;
  }
  c->frame_fd = -1;
}

void conn_frame_release(rt_conn_t *c) {
  frame_fd_close(c);
  c->frame_fd_errno = 0;
  c->frame_fds = 0;
  free(c->frame);
  c->frame = NULL;
  c->data_off = 0;
  c->server->buffered -= c->frame_bytes;
  c->frame_bytes = 0;
}

static void on_taker_close(uv_handle_t *h) {
  free(h->data);
}

/* Takes the descriptors libuv received with the bytes just read (an ipc
 * pipe collects them); they belong to the frame being read: the first is
 * kept for it, the others closed and counted. libuv hands a descriptor
 * over only through uv_accept onto a handle, so it goes through a pipe
 * handle that is closed at once, keeping a duplicate. Called while the
 * connection is reading: uv_accept restarts the read watcher. */
void conn_take_fds(rt_conn_t *c) {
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
  rt_request_t r = {.is_unix = c->is_unix,
                    .regions = &c->regions,
                    .fd = c->frame_fd, /* rt_dispatch_frame's from now on */
                    .fd_errno = c->frame_fd_errno,
                    .n_fds = c->frame_fds,
                    .fds_short = fds_short(s),
                    .conn_owed = c->owed_out, /* before this frame's answer */
                    .owing = s->n_owing + (c->owed_out == 0)};
  s->held_fds -= c->frame_fd >= 0;
  c->frame_fd = -1;
  c->frame_fd_errno = 0;
  c->frame_fds = 0;
  rt_dispatch_frame(&s->dispatch, &r, &c->fh, p->frame, p->frame + c->data_off,
                    &p->a);
  if (p->a.ready) /* nothing refers to the request bytes any more */
    slot_frame_release(p);
  slot_owe(p, p->a.ready ? encoded_bytes(&p->a.enc) : p->a.est_out);
  if (over_marks(c) && !(c->flags & RT_CONN_PAUSED)) {
    c->flags |= RT_CONN_PAUSED;
    conn_count(s, RT_STAT_read_paused, 1);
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
 * twice what its client really sent. 0, or -1 after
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

void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf) {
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

void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf) {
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
  conn_count(c->server, RT_STAT_bytes_in, (uint64_t)nread);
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
