/* Dispatch: one handler per request frame type (build, ping, info, stats,
 * and the refusal of any other type). Handlers see a whole frame as bytes
 * and fill an answer slot; they know nothing of sockets, so a test can call
 * them on a request and decode what they wrote. */
#ifndef RT_DISPATCH_H
#define RT_DISPATCH_H

#include <stdint.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "server/daemon/queue.h"
#include "server/daemon/settings.h"
#include "server/daemon/shm.h"
#include "server/daemon/stats.h"

typedef struct rt_dispatch rt_dispatch_t;

/* The part of --max-output-bytes (1/RT_OUTPUT_RESERVE_PART of it) kept
 * for connections that owe little: clients that never read their answers
 * cannot cost the others their service (dispatch.c, check_output). */
#define RT_OUTPUT_RESERVE_PART 4

/* What the handlers need of the daemon; the daemon fills it in once, a test
 * with its own submit and depth. */
struct rt_dispatch {
  const rt_config_t *cfg;  /* limits */
  rt_stats_t *stats;       /* counted into */
  const char *device_name; /* for Info */
  int device_is_gpu;       /* for Info */
  int stopping;            /* shutdown began: builds get SHUTTING_DOWN */
  unsigned connections;    /* open now, for Stats */
  uint64_t output_held;    /* answer bytes owed over all connections (being
                              built, or not yet written) */
  uint64_t work_held;      /* memory estimates of the builds queued or
                              running */
  /* Hands a checked build to the device: 0, or -1 when its queue is full. */
  int (*submit)(rt_dispatch_t *d, rt_job_t *job);
  /* Builds waiting or running on the device now, for Stats. */
  unsigned (*queue_depth)(rt_dispatch_t *d);
  /* Bytes of address space the process may still map (RLIMIT_AS less what
   * it maps now, but for the engine's buffers kept for reuse), UINT64_MAX
   * when unlimited, and in *heap_free the heap's free bytes, mapped and
   * reusable by host arrays; NULL: unlimited. */
  uint64_t (*memory_left)(rt_dispatch_t *d, uint64_t *heap_free);
  void *data; /* for submit and queue_depth */
};

/* What one request frame brings beside its bytes, from its connection:
 * filled by the connection for each frame and passed to rt_dispatch_frame,
 * which takes fd (closes it, or keeps it as a region) in every case. */
typedef struct {
  int is_unix;           /* it came on the Unix socket */
  rt_regions_t *regions; /* its connection's shared-memory regions */
  int fd;                /* the first descriptor that came with it, or -1 */
  int fd_errno;          /* fd is -1 though one came: why the daemon could
                            not keep it (EMFILE: its own limit) */
  unsigned n_fds;        /* descriptors that came with it */
  int fds_short;         /* the daemon is near its open-file limit: a
                            descriptor sent may have been dropped */
  uint64_t conn_owed;    /* answer bytes its connection owes already */
  unsigned owing;        /* connections owing answers, its own counted
                            whether or not it does yet */
} rt_request_t;

/* One request's answer. After rt_dispatch_frame either `ready` is set and
 * enc holds the answer (enc.head NULL: not even an Error could be encoded),
 * or `queued` is set and the job is on the device: the frame's rays must
 * live until rt_dispatch_job_done. */
typedef struct {
  uint32_t request_id;     /* echoed in the answer */
  int ready;               /* enc holds the answer */
  int queued;              /* job handed to submit, not yet done */
  rt_encoded_t enc;        /* the answer frame: header + meta, then parts */
  rt_job_t job;            /* the build, for a build request */
  uint64_t est_out;        /* a queued build: its answer's size, estimated */
  uint64_t est_work;       /* a queued build: the memory it needs, estimated */
  rt_regions_t *regions;   /* a shared-memory build: its connection's */
  rt_shm_region_t *region; /* and its region, referenced until freed */
  uint64_t out_offset, out_size; /* where its answer goes in the region */
  int in_region; /* the whole answer fit there: it goes there, else
                    inline (set on the device thread, read after) */
} rt_answer_t;

/* Estimates from a build request alone, before any work: the bytes of its
 * answer frame and the memory the build needs (the engine's buffers and
 * the tree), both meant as upper bounds for the rays a renderer sends. */
uint64_t rt_build_answer_bytes(uint32_t n_rays, const rt_options_t *opt);
uint64_t rt_build_work_bytes(uint32_t n_rays, const rt_options_t *opt);

/* Answers the whole frame h (meta_len bytes at meta, data_len at data) of
 * request r into a, which the caller zeroed; r->fd is taken. Counts it
 * under `requests`. */
void rt_dispatch_frame(rt_dispatch_t *d, rt_request_t *r,
                       const rt_frame_header_t *h, const uint8_t *meta,
                       const uint8_t *data, rt_answer_t *a);

/* The device finished a's job: encodes its tree (which the job keeps, for
 * the write) or its error. server_s is the time since the frame was read. */
void rt_dispatch_job_done(rt_dispatch_t *d, rt_answer_t *a, double server_s);

/* a's queued job was taken off the queue unrun: its client left. */
void rt_dispatch_job_cancelled(rt_dispatch_t *d, rt_answer_t *a);

/* a's job ran, but its client had left: its answer is dropped. */
void rt_dispatch_job_dropped(rt_dispatch_t *d, rt_answer_t *a);

/* Makes a an Error answer of code with msg, counted under `errors` and the
 * code's counter. */
void rt_answer_error(rt_dispatch_t *d, rt_answer_t *a, rt_code_t code,
                     const char *msg);

/* Frees what a holds: its encoded answer, its job's tree and its
 * reference to a region. */
void rt_answer_free(rt_answer_t *a);

#endif
