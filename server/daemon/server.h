/* raytreed: the daemon around the engine. loop.c owns the libuv loop,
 * listeners, signals and the lifecycle (start, shutdown, the socket file);
 * conn.c, conn_read.c and conn_write.c own connections (conn.h): framing,
 * answers in request order, budgets, backpressure and timeouts, and report
 * upward only through rt_server_t.on_settled; dispatch.c answers each whole
 * frame; settings.h lists every flag. None knows about kernels: builds go
 * through the device queue (queue.h). */
#ifndef RT_SERVER_H
#define RT_SERVER_H

#include <signal.h>
#include <stdint.h>
#include <sys/types.h>
#include <uv.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "server/daemon/dispatch.h"
#include "server/daemon/peer.h"
#include "server/daemon/queue.h"
#include "server/daemon/settings.h"
#include "server/daemon/shm.h"
#include "server/daemon/stats.h"
#include "server/engine/engine.h"

/* XX(signal, action): what each signal does to the daemon. STOP: stop
 * accepting, answer every accepted request, exit 0 (docs/PROTOCOL.md
 * section 8). IGNORE: a log line and nothing else; the log is stderr, with
 * nothing to reopen. Every signal whose default action ends the process and
 * that an operator, a library or a profiler may send is here: a timer
 * library's SIGALRM, a profiler's SIGPROF or SIGVTALRM, an asynchronous I/O
 * setup's SIGIO, a file-size limit's SIGXFSZ must not kill the daemon with
 * answers owed; a CPU-time limit (SIGXCPU) or a power failure (SIGPWR) asks
 * for an orderly stop. libLLVM's handlers would kill at once, or worse,
 * undo the other handlers. SIGPIPE is ignored outright (start_signals). */
/* clang-format off */
#define RT_SIGNAL_MAP(XX)                                                      \
  XX(SIGTERM, STOP)                                                            \
  XX(SIGINT, STOP)                                                             \
  XX(SIGQUIT, STOP)                                                            \
  XX(SIGXCPU, STOP)                                                            \
  XX(SIGPWR, STOP)                                                             \
  XX(SIGHUP, IGNORE)                                                           \
  XX(SIGUSR1, IGNORE)                                                          \
  XX(SIGUSR2, IGNORE)                                                          \
  XX(SIGALRM, IGNORE)                                                          \
  XX(SIGVTALRM, IGNORE)                                                        \
  XX(SIGPROF, IGNORE)                                                          \
  XX(SIGIO, IGNORE)                                                            \
  XX(SIGXFSZ, IGNORE)
/* clang-format on */
#define RT_SIGNAL_STOP 1
#define RT_SIGNAL_IGNORE 0
enum {
#define XX(sig, action) +1
  RT_N_SIGNALS = 0 RT_SIGNAL_MAP(XX)
#undef XX
};

typedef struct rt_conn rt_conn_t;
typedef struct rt_server rt_server_t;

/* One answer slot, in request order per connection. */
typedef struct rt_pending rt_pending_t;
struct rt_pending {
  rt_pending_t *next;   /* next answer of the same connection */
  rt_conn_t *conn;      /* owner; its refs count this slot */
  rt_answer_t a;        /* the answer (dispatch.h), its job when a build */
  uint8_t *frame;       /* the request's meta + data (its rays) */
  size_t frame_bytes;   /* its size, counted in the server's buffered */
  uint64_t received_ns; /* uv_hrtime when the frame was whole */
  uint64_t owed;        /* answer bytes counted for it in the connection's
                           and server's owed_out: an estimate while it is
                           built, then the encoded size until written */
  uv_write_t write;     /* the write of a.enc */
};

/* Connection flags. */
#define RT_CONN_CLOSING 1u  /* uv_close called; freed when refs drop to 0 */
#define RT_CONN_PAUSED 2u   /* reading stopped by backpressure */
#define RT_CONN_FAREWELL 4u /* close once the queued answers are written */
#define RT_CONN_CLOSED 8u   /* the close callback ran */
#define RT_CONN_EOF 16u     /* the client finished sending */
#define RT_CONN_DRAIN 32u   /* goodbye sent: discard input until EOF */
#define RT_CONN_REFUSED                                                        \
  64u /* over a connection cap: counts toward none,                            \
         closed once its Error is written */

struct rt_conn {
  union {
    uv_tcp_t tcp;
    uv_pipe_t pipe;
    uv_stream_t stream;
    uv_handle_t handle;
  } h;                    /* the libuv stream; h.handle.data = this */
  rt_server_t *server;    /* back pointer */
  rt_conn_t *prev, *next; /* the server's list of connections */
  unsigned flags;         /* RT_CONN_* */
  unsigned refs;          /* answer slots alive (queued, on the device or
                             being written) */
  uint8_t hdr[RT_FRAME_HEADER_SIZE]; /* the header being read */
  size_t hdr_got;                    /* bytes of hdr read */
  rt_frame_header_t fh;        /* the parsed header, once hdr_got is full */
  uint8_t *frame;              /* meta, then data at data_off */
  size_t data_off;             /* where the data starts in frame (aligned) */
  size_t frame_bytes;          /* frame's allocated size, counted in
                                  server->buffered; grows with what arrives */
  uint64_t body_len, body_got; /* meta_len + data_len, and bytes read */
  rt_pending_t *head, *tail;   /* answers not yet written, in request order */
  unsigned n_pending;          /* slots in head..tail */
  uint64_t last_activity_ns;   /* the last byte read or written */
  uint64_t read_progress_ns;   /* the last byte of a partial frame */
  uint64_t frame_start_ns;     /* when its first header byte came */
  uint64_t frame_deadline_ns;  /* the partial frame must be whole by then */
  uint64_t owed_out;           /* answer bytes owed: being built or not
                                  yet written (rt_pending_t.owed) */
  rt_peer_t peer;              /* who is at the other end */
  uint64_t bytes_queued;       /* answer bytes handed to uv_write */
  uint64_t sent_seen;          /* bytes_sent at the last tick */
  uint64_t sent_progress_ns;   /* when the kernel last took an answer byte,
                                  or had none waiting */
  uint64_t write_mark_ns;      /* the start of the window in which the
                                  client must read --min-read-rate: when
                                  its write queue was last empty, or the
                                  last window it passed */
  uint64_t write_mark_bytes;   /* bytes the kernel had taken then */
  uint64_t drain_since_ns;     /* when the goodbye's drain started */
  uv_shutdown_t shutdown;      /* the goodbye: our write side closed first */
  int is_unix;                 /* on the Unix socket: an ipc pipe, which
                                  receives descriptors (SCM_RIGHTS) */
  int frame_fd;                /* the first descriptor that came with the
                                  frame being read, or -1 */
  int frame_fd_errno;          /* why it is -1 though one came: the
                                  daemon could not keep it (EMFILE) */
  unsigned frame_fds;          /* descriptors that came with it */
  rt_regions_t regions;        /* its shared-memory regions (shm.h) */
};

struct rt_server {
  uv_loop_t *loop;
  rt_config_t cfg;
  rt_engine_t *engine;
  rt_queue_t queue;        /* the device's queue */
  rt_dispatch_t dispatch;  /* what the request handlers see */
  uv_pipe_t unix_listener; /* --socket */
  uv_tcp_t tcp_listener;   /* --tcp, when asked */
  int have_tcp;
  uv_signal_t signals[RT_N_SIGNALS]; /* RT_SIGNAL_MAP, in order */
  int sock_bound;                    /* the socket file below is ours */
  dev_t sock_dev;                    /* its device and inode, as bound */
  ino_t sock_ino;
  unsigned fd_room;          /* connections the open-file limit
                                leaves room for; 0: no limit known */
  unsigned accept_failures;  /* since the last log line about them */
  uint64_t accept_logged_ns; /* that line's time */
  uv_timer_t tick;           /* timeouts */
  rt_conn_t *conns;          /* open connections */
  unsigned n_conns;          /* open connections */
  unsigned n_refused;        /* of those, refused ones writing their Error */
  unsigned live_conns;       /* connection structs not yet freed (a closed
                                one lives while a build refers to it) */
  /* The connection layer's one call upward: a connection was freed or a
   * build finished, so shutdown may be complete. Set by loop.c. */
  void (*on_settled)(rt_server_t *s);
  int finished; /* shutdown complete: handles closing */
  int stopping; /* SIGTERM or SIGINT seen */
  rt_stats_t stats;
  uint64_t buffered; /* request bytes held now: frames being read or
                        waiting for the device */
  uint64_t owed_out; /* answer bytes owed over all connections */
  unsigned n_owing;  /* connections whose owed_out is not 0 */
  unsigned held_fds; /* descriptors held for frames still being read */
  uint64_t output_refusals_seen; /* limit_output at the last tick */
  char tcp_name[128];            /* the bound TCP address, for the ready line */
};

/* Blocks (1) or unblocks (0) the signals of RT_SIGNAL_MAP in the calling
 * thread.
 * main() blocks them before any thread starts, so threads inherit the
 * block; rt_server_start unblocks them in the loop thread alone. */
void rt_block_signals(int block);

/* Sets up listeners, the device queue, signals and timers on loop.
 * Returns 0, or -1 with a message on stderr. */
int rt_server_start(rt_server_t *s, uv_loop_t *loop, rt_engine_t *engine,
                    const rt_config_t *cfg);

/* Runs the loop until shutdown has answered every accepted request; then
 * removes the socket file. Returns the process exit status. */
int rt_server_run(rt_server_t *s);

/* conn.c: accepts one connection from a listener (the Unix one when
 * is_unix). */
void rt_conn_accept(rt_server_t *s, uv_stream_t *listener, int is_unix);

/* conn.c: the device finished a job. */
void rt_conn_job_done(rt_queue_t *q, rt_job_t *job);

/* conn.c: closes idle and stuck connections; called by the tick. */
void rt_conn_check_timeouts(rt_server_t *s, uint64_t now_ns);

/* conn.c: shutdown started: stop reading; close connections that owe no
 * answers. */
void rt_conn_begin_shutdown(rt_server_t *s);

/* conn.c: answers owed over all connections (queued, on the device or
 * being written). */
unsigned rt_conn_owed(const rt_server_t *s);

#endif
