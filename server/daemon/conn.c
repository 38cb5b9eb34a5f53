/* Connections, their life (conn.h has the map of the three files): accept
 * and its caps, the goodbye and its drain, close and free, timeouts and
 * shutdown. Handlers never free a connection: they close it, and memory
 * goes when the close callback has run and no answer slot refers to it any
 * more. The one call upward is s->on_settled. */
#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "server/daemon/conn.h"
#include "server/daemon/log.h"

/* How long a goodbye waits for the client's EOF while draining its input,
 * at most (and never longer than --slow-timeout). */
#define RT_DRAIN_MAX_S 1.0

void conn_free_if_done(rt_conn_t *c) {
  if ((c->flags & RT_CONN_CLOSED) && c->refs == 0) {
    rt_server_t *s = c->server;
    conn_frame_release(c);
    rt_regions_clear(&c->regions); /* no build refers to any now */
    free(c);
    s->live_conns--;
    s->on_settled(s);
  }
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
void conn_close_if_farewell_done(rt_conn_t *c) {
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
  conn_count(s, RT_STAT_connections_closed, 1);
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

void conn_close(rt_conn_t *c) {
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
  conn_count(s, RT_STAT_connections_accepted, 1);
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
      conn_count(s, why, 1);
      rt_log(RT_LOG_WARN, "closing a connection %s", reason);
      conn_close(c);
    } else if (c->hdr_got == 0 && c->h.stream.write_queue_size == 0 &&
               c->n_pending == 0 && c->refs == 0 &&
               now - c->last_activity_ns > idle) {
      conn_count(s, RT_STAT_closed_idle, 1);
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
