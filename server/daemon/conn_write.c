/* Connections, answering: one slot an answer, in request order, charged
 * to the connection's and the server's budgets until its last byte is
 * written; backpressure by those marks (conn.h). */
#include <stdlib.h>
#include <string.h>

#include "server/daemon/conn.h"
#include "server/daemon/log.h"

/* The same for the request bytes an answer slot still holds. */
void slot_frame_release(rt_pending_t *p) {
  free(p->frame);
  p->frame = NULL;
  p->conn->server->buffered -= p->frame_bytes;
  p->frame_bytes = 0;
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
 * for connections that owe nothing. So clients that never read hold at most
 * their shares, however many they are, and a well-behaved one still gets
 * served. */
uint64_t owed_share(const rt_conn_t *c) {
  const rt_server_t *s = c->server;
  uint64_t max = s->cfg.max_output_bytes;
  uint64_t pool = max - max / RT_OUTPUT_RESERVE_PART;
  uint64_t owing = s->n_owing + (c->owed_out == 0);
  uint64_t share = pool / owing;
  return share < s->cfg.max_queued_output ? share : s->cfg.max_queued_output;
}

void slot_owe(rt_pending_t *p, uint64_t bytes) {
  slot_charge(p, sizeof(rt_pending_t) + bytes);
}

uint64_t encoded_bytes(const rt_encoded_t *enc) {
  return enc->head ? enc->head_len + enc->data_len : 0;
}

/* Releases an answer slot that is no longer in the connection's queue. */
void slot_free(rt_pending_t *p) {
  rt_conn_t *c = p->conn;
  slot_charge(p, 0);
  rt_answer_free(&p->a);
  slot_frame_release(p);
  free(p);
  c->refs--;
  conn_free_if_done(c);
}

void slot_unlink(rt_conn_t *c, rt_pending_t *p) {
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

rt_pending_t *slot_new(rt_conn_t *c, uint32_t request_id) {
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
void conn_refuse(rt_conn_t *c, const rt_error_t *err, rt_stat_id_t why) {
  conn_count(c->server, why, 1);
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
int over_marks(const rt_conn_t *c) {
  return c->refs >= c->server->cfg.max_inflight ||
         (c->owed_out > 0 && c->owed_out >= owed_share(c));
}

void conn_resume_if_below(rt_conn_t *c) {
  if (!(c->flags & RT_CONN_PAUSED) || (c->flags & RT_CONN_CLOSING) ||
      (c->flags & RT_CONN_FAREWELL) || c->server->stopping || over_marks(c))
    return;
  c->flags &= ~RT_CONN_PAUSED;
  uv_read_start(&c->h.stream, on_alloc, on_read);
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
uint64_t bytes_sent(const rt_conn_t *c) {
  return c->bytes_queued - c->h.stream.write_queue_size;
}

/* Writes every ready answer at the head of the queue, in order. */
void conn_flush(rt_conn_t *c) {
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
    conn_count(s, RT_STAT_bytes_out, bytes);
    rt_stats_latency(&s->stats, (double)(uv_hrtime() - p->received_ns) / 1e6);
  }
  conn_close_if_farewell_done(c);
}

void rt_conn_job_done(rt_queue_t *q, rt_job_t *job) {
  (void)q;
  rt_pending_t *p = job->owner;
  rt_conn_t *c = p->conn;
  rt_server_t *s = c->server;
  slot_frame_release(p); /* the rays are no longer needed */
  if (c->flags & RT_CONN_CLOSING) {
    rt_dispatch_job_dropped(&s->dispatch, &p->a);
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
