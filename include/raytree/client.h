/* The raytree C client: talks to raytreed over a Unix socket or TCP
 * (docs/PROTOCOL.md). Blocking calls, each within the client's timeout
 * (rt_client_set_timeout); no globals, no threads. Every call that takes
 * options takes NULL for the defaults (rt_options_default). One client is
 * one connection; use it from one thread at a time.
 *
 *   rt_error_t err;
 *   rt_client_t *c = rt_client_connect(RT_DEFAULT_SOCKET, &err);
 *   rt_tree_t t;
 *   if (c && rt_client_build(c, &batch, &opt, &t, &err) == RT_EOK) {
 *     ... t.perm, t.leaves, t.first, t.count ...
 *     rt_tree_free(&t);
 *   }
 *   rt_client_close(c);
 *
 * To keep several requests in flight, call rt_client_send_build several
 * times, then rt_client_recv_build as often: answers come in request order,
 * and each answer's request id is checked against the request it answers.
 * poll() rt_client_fd for POLLIN to learn that an answer is arriving, so a
 * renderer can trace one batch while the daemon classifies the next
 * (client/tools/overlap.c).
 *
 * Every call clears err when it succeeds. A request the daemon refused
 * returns its code (RT_EINVALID_RAY, RT_EBUSY, ...) with the daemon's
 * message, and the connection stays usable. A failure that leaves the
 * connection mid-frame (a timeout, a daemon that hung up, an answer that is
 * not what was asked for: RT_EIO or RT_EPROTOCOL) breaks the connection:
 * every later call on it fails with RT_EIO, so no stale answer can ever be
 * taken for a later request's. Close it and connect again. */
#ifndef RAYTREE_CLIENT_H
#define RAYTREE_CLIENT_H

#include <stddef.h>
#include <stdint.h>

#include "error.h"
#include "tree.h"

#ifdef __cplusplus
extern "C" {
#endif

/* Where raytreed listens unless told otherwise: the systemd unit's runtime
 * directory and the Docker images' socket volume. Every tool defaults to
 * it. */
#define RT_DEFAULT_SOCKET "/run/raytree/raytree.sock"

/* The timeout of connecting and of each call unless rt_client_set_timeout
 * says otherwise: 30 s, room for a 16M-ray build on a CPU device. */
#define RT_CLIENT_TIMEOUT_MS 30000

typedef struct rt_client rt_client_t;

/* Connects to a daemon's Unix socket, waiting at most RT_CLIENT_TIMEOUT_MS.
 * NULL with err on failure; free with rt_client_close. */
rt_client_t *rt_client_connect(const char *socket_path, rt_error_t *err);

/* Connects over TCP to host (an IP address or name) and port. */
rt_client_t *rt_client_connect_tcp(const char *host, int port, rt_error_t *err);

/* The same, waiting at most timeout_ms to connect (<= 0: for ever); the
 * client's calls then get the same timeout. */
rt_client_t *rt_client_connect_timeout(const char *socket_path, int timeout_ms,
                                       rt_error_t *err);
rt_client_t *rt_client_connect_tcp_timeout(const char *host, int port,
                                           int timeout_ms, rt_error_t *err);

/* Sets the timeout of each later call, in milliseconds (<= 0: none). The
 * timeout is a deadline: the whole call, every byte it sends and receives
 * (rt_client_build: the request and its answer), completes within
 * timeout_ms of the call's start, however steadily bytes flow. A call
 * that does not fails with RT_EIO ("... did not complete within the N ms
 * timeout") and breaks the connection. Connecting is bounded alike. */
void rt_client_set_timeout(rt_client_t *c, int timeout_ms);

/* The connection's file descriptor, to poll() for an answer before
 * rt_client_recv_build; it stays the client's (never close it). */
int rt_client_fd(const rt_client_t *c);

/* Requests sent whose answers have not been received. */
uint32_t rt_client_in_flight(const rt_client_t *c);

/* Closes the connection and frees c. NULL is allowed. */
void rt_client_close(rt_client_t *c);

/* Sends one build request (the rays are copied onto the socket before it
 * returns) and gives its request id when request_id is not NULL. A batch
 * of 0 rays is a valid request. Options out of range are refused here
 * (rt_options_check: RT_EINVALID_ARGUMENT, nothing sent, the connection
 * still usable).
 *
 * With leaf_order = RT_LEAF_ORDER_INDEX each answer that has nodes and
 * leaves is checked (O(n)) to hold each leaf's rays in ascending index
 * order: a daemon that predates leaf_order ignores the option and answers
 * in key order, and that answer is RT_EPROTOCOL ("does not know
 * leaf_order") and breaks the connection. Without nodes or leaves there is
 * nothing to check: look for "leaf_order" in rt_client_info's options. */
rt_code_t rt_client_send_build(rt_client_t *c, const rt_batch_t *batch,
                               const rt_options_t *opt, uint32_t *request_id,
                               rt_error_t *err);

/* Receives the answer to the oldest request in flight: a tree in *out
 * (rt_tree_free it, a view too; zeroed on failure), or the daemon's refusal
 * as its code and message. The answer's request id goes to *request_id
 * when not NULL. RT_EINVALID_ARGUMENT when no request is in flight. */
rt_code_t rt_client_recv_build(rt_client_t *c, uint32_t *request_id,
                               rt_tree_t *out, rt_error_t *err);

/* Sends one request and waits for its answer, both within one timeout.
 * Needs no builds in flight (RT_EINVALID_ARGUMENT otherwise). opt NULL:
 * the defaults. */
rt_code_t rt_client_build(rt_client_t *c, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err);

/* Shared-memory batches (Unix socket only; docs/PROTOCOL.md section 12).
 * A region is a memfd the client creates, seals against shrinking, maps
 * and registers once; then many builds read their rays from it in place
 * and get their answers written into it, with no ray or result array on
 * the socket. rt_shm_layout places one batch and the output area its
 * answer needs at most; rt_client_region_for_rays makes a region for one:
 *
 *   rt_shm_batch_t b;
 *   rt_region_t *r = rt_client_region_for_rays(c, n, &opt, &b, &err);
 *   float *o = rt_shm_origins(r, &b), *d = rt_shm_directions(r, &b);
 *   ... write n x 3 floats at o and at d ...
 *   rt_client_build_shm(c, r, &b, &opt, &t, &err);  (t's arrays lie in r)
 *   rt_tree_free(&t);                               (frees nothing of r)
 *   rt_client_region_free(c, r, &err);
 *
 * or by hand, by name (a region may hold several batches: rt_shm_layout
 * lays each out from where the one before ended):
 *
 *   rt_shm_batch_t b = {.n = n,
 *                       .origins_offset = 0,
 *                       .directions_offset = 12 * n,
 *                       .out_offset = 24 * n,
 *                       .out_size = rt_shm_out_bytes(n, &opt)};
 *
 * A tree that answers a shared-memory build (from rt_client_build_shm, or
 * from rt_client_recv_build for a request sent by rt_client_send_build_shm)
 * is a view (view = 1): its arrays point into the region's output area
 * and stay valid until that area is reused or the region freed.
 * rt_tree_free on it frees nothing and only zeroes the tree. */
typedef struct rt_region rt_region_t;

/* Where a shared-memory build's rays and answer lie in its region, in
 * bytes from the region's start: origins and directions n x 3 float32
 * each (offsets a multiple of 4; 64 lets a CPU device read them best),
 * the answer's arrays in [out_offset, out_offset + out_size) (a multiple
 * of 8). Fill it by name, as above, or with rt_shm_layout. */
typedef struct {
  size_t n;
  uint64_t origins_offset, directions_offset;
  uint64_t out_offset, out_size;
} rt_shm_batch_t;

/* Creates a region of `bytes` (memfd_create with MFD_ALLOW_SEALING, sealed
 * F_SEAL_SHRINK | F_SEAL_GROW, mapped) and registers it with the daemon
 * in one round trip. NULL with err on failure (RT_EINVALID_ARGUMENT on
 * TCP, the daemon's refusal, RT_EIO ...). */
rt_region_t *rt_client_region_new(rt_client_t *c, size_t bytes,
                                  rt_error_t *err);

/* The region's first byte (page aligned) and its size. */
void *rt_region_data(const rt_region_t *r);
size_t rt_region_size(const rt_region_t *r);

/* Unregisters r (a round trip; needs no builds in flight) and unmaps it;
 * r is freed whatever the daemon says. With c NULL (the connection is
 * gone: the daemon unmaps it once a build still running from it ends,
 * and writes no answer into it), it only unmaps. */
rt_code_t rt_client_region_free(rt_client_t *c, rt_region_t *r,
                                rt_error_t *err);

/* The output area a build of n rays with opt (NULL: the defaults) needs
 * at most: a proven bound from n, leaf_size, max_depth and want (the
 * proof is in client.c) that every answer fits. A smaller area may lose
 * a build: the daemon finds that an answer does not fit only once its
 * tree is built (RT_EINVALID_ARGUMENT, naming the size needed). Some
 * batches come near the bound (docs/PROTOCOL.md section 12.3); the usual
 * ones need far less: at 2^20 rays and the defaults the bound is 34 MB,
 * the answers of client/rays/rays.h's distributions 4.8 to 9.4 MB. */
uint64_t rt_shm_out_bytes(size_t n, const rt_options_t *opt);

/* Lays out one batch of n rays from byte `at` of a region into *b: the
 * origins, the directions and an output area of rt_shm_out_bytes(n, opt)
 * bytes, each at a multiple of 64. Returns the byte after the output
 * area: the size of a region for this batch alone (at 0), or where the
 * next batch of a region may be laid out. */
uint64_t rt_shm_layout(size_t n, const rt_options_t *opt, uint64_t at,
                       rt_shm_batch_t *b);

/* A region laid out for one batch of n rays (rt_shm_layout from 0, into
 * *b) and registered, as rt_client_region_new. */
rt_region_t *rt_client_region_for_rays(rt_client_t *c, size_t n,
                                       const rt_options_t *opt,
                                       rt_shm_batch_t *b, rt_error_t *err);

/* Where b's origins, and its directions, lie in r: write b->n x 3 floats
 * at each. NULL when they do not lie inside r. */
float *rt_shm_origins(const rt_region_t *r, const rt_shm_batch_t *b);
float *rt_shm_directions(const rt_region_t *r, const rt_shm_batch_t *b);

/* Sends a build whose rays lie in r; its answer comes through
 * rt_client_recv_build, in order with the other requests. */
rt_code_t rt_client_send_build_shm(rt_client_t *c, rt_region_t *r,
                                   const rt_shm_batch_t *b,
                                   const rt_options_t *opt,
                                   uint32_t *request_id, rt_error_t *err);

/* Sends and waits for one shared-memory build within one timeout; *out is
 * a view into r (see above). opt NULL: the defaults. */
rt_code_t rt_client_build_shm(rt_client_t *c, rt_region_t *r,
                              const rt_shm_batch_t *b, const rt_options_t *opt,
                              rt_tree_t *out, rt_error_t *err);

/* A round trip with no work: RT_EOK when the daemon answers. Like
 * rt_client_stat and rt_client_info, it needs no builds in flight
 * (RT_EINVALID_ARGUMENT otherwise). */
rt_code_t rt_client_ping(rt_client_t *c, rt_error_t *err);

/* Reads one counter of the daemon's stats by name ("builds",
 * "limit_rays", ...); RT_EINVALID_ARGUMENT when there is no such one. */
rt_code_t rt_client_stat(rt_client_t *c, const char *name, uint64_t *value,
                         rt_error_t *err);

/* The limits a daemon reports in its Info answer (docs/PROTOCOL.md section
 * 6.2), in the order it sends them, one uint64_t field each in rt_info_t;
 * 0 when the daemon does not report it. test_dispatch checks this list
 * against what the daemon sends, name for name. */
/* clang-format off */
#define RT_INFO_LIMIT_MAP(XX)                                                  \
  XX(max_rays)            /* rays in one build request */                     \
  XX(max_frame_bytes)     /* bytes of one request frame */                    \
  XX(max_connections)     /* connections open at once */                      \
  XX(queue_depth)         /* builds waiting for the device */                 \
  XX(idle_timeout_ms)     /* an idle connection is closed after this */       \
  XX(slow_timeout_ms)     /* closed when stuck this long mid-frame, or not    \
                             reading its answers */                           \
  XX(max_inflight)        /* requests in flight on one connection */          \
  XX(max_queued_output)   /* answer bytes owed to one connection at most */   \
  XX(max_buffered_bytes)  /* request bytes held over all connections */       \
  XX(frame_timeout_ms)    /* a frame must be whole this long after its first  \
                             byte, plus its size at min_frame_rate */         \
  XX(min_frame_rate)      /* bytes a second a frame must average beyond       \
                             frame_timeout_ms */                              \
  XX(min_read_rate)       /* bytes a second a client must read while answers  \
                             wait for it */                                   \
  XX(max_connections_per_uid) /* Unix connections of one user; 0: no cap */   \
  XX(max_connections_per_ip)  /* TCP connections of one address; 0: no cap */ \
  XX(max_output_bytes)    /* answer bytes owed over all connections */        \
  XX(max_build_bytes)     /* memory one build may need, by its estimate */    \
  XX(max_shm_bytes)       /* bytes of regions one connection may map */       \
  XX(max_regions)         /* regions one connection may register */           \
  XX(max_meta_bytes)      /* bytes of one meta message */                     \
  XX(max_meta_fields)     /* fields in one request meta the daemon decodes */ \
  XX(max_leaf_size)       /* largest leaf_size option */                      \
  XX(max_depth)           /* largest max_depth option */
/* clang-format on */

/* What the daemon says about itself. */
typedef struct {
  char version[32];          /* raytreed's version, e.g. "0.1.0" */
  uint32_t protocol_version; /* the frame version it speaks */
  char device_name[256];     /* the OpenCL device's name */
  char device_type[8];       /* "GPU" or "CPU" */
#define XX(name) uint64_t name;
  RT_INFO_LIMIT_MAP(XX)
#undef XX
} rt_info_t;

/* Asks the daemon for its version, device and limits, into *info. */
rt_code_t rt_client_info(rt_client_t *c, rt_info_t *info, rt_error_t *err);

/* The daemon's device name, into buf. */
rt_code_t rt_client_device(rt_client_t *c, char *buf, size_t len,
                           rt_error_t *err);

#ifdef __cplusplus
}
#endif

#endif
