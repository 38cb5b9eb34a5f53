/* The connection layer's own header, shared by its three files and no one
 * else (server.h declares what loop.c calls):
 *   conn.c        a connection's life: accept and its caps, goodbye and
 *                 drain, close and free, timeouts, shutdown;
 *   conn_read.c   frames read into place, descriptors taken, a whole frame
 *                 handed to dispatch.c;
 *   conn_write.c  answer slots in request order, the budgets they are
 *                 charged to, backpressure, writes. */
#ifndef RT_CONN_H
#define RT_CONN_H

#include "server/daemon/server.h"

static inline void conn_count(rt_server_t *s, rt_stat_id_t id, uint64_t n) {
  s->stats.counter[id] += n;
}

/* conn.c */
void conn_close(rt_conn_t *c);        /* uv_close once; freed when done */
void conn_free_if_done(rt_conn_t *c); /* closed and no slot refers to it */
void conn_close_if_farewell_done(rt_conn_t *c); /* goodbye once owed none */

/* conn_read.c */
void conn_take_fds(rt_conn_t *c);      /* descriptors the last read brought */
void frame_fd_close(rt_conn_t *c);     /* the held descriptor, if any */
void conn_frame_release(rt_conn_t *c); /* the frame being read, dropped */
void on_alloc(uv_handle_t *h, size_t suggested, uv_buf_t *buf);
void on_read(uv_stream_t *st, ssize_t nread, const uv_buf_t *buf);

/* conn_write.c */
rt_pending_t *slot_new(rt_conn_t *c, uint32_t request_id);
void slot_free(rt_pending_t *p); /* a slot out of the queue */
void slot_unlink(rt_conn_t *c, rt_pending_t *p);
void slot_owe(rt_pending_t *p, uint64_t bytes); /* charge its answer */
void slot_frame_release(rt_pending_t *p);       /* the request bytes it holds */
uint64_t encoded_bytes(const rt_encoded_t *enc);
uint64_t owed_share(const rt_conn_t *c); /* what c may owe before pausing */
int over_marks(const rt_conn_t *c);      /* reading must stop */
void conn_resume_if_below(rt_conn_t *c);
void conn_refuse(rt_conn_t *c, const rt_error_t *err, rt_stat_id_t why);
void conn_flush(rt_conn_t *c);           /* writes the ready answers */
uint64_t bytes_sent(const rt_conn_t *c); /* answer bytes the kernel took */

#endif
