/* The raytree C client: talks to raytreed over a Unix socket or TCP
 * (docs/PROTOCOL.md). Blocking calls, no globals, no threads. One client is
 * one connection; use it from one thread at a time.
 *
 *   rt_client_t *c = rt_client_connect("/run/raytree/raytree.sock", &err);
 *   rt_tree_t t;
 *   if (rt_client_build(c, &batch, &opt, &t, &err) == RT_EOK) {
 *     ... t.perm, t.leaves, t.first, t.count ...
 *     rt_tree_free(&t);
 *   }
 *   rt_client_close(c);
 *
 * To keep several requests in flight, call rt_client_send_build several
 * times, then rt_client_recv_build as often: answers come in request order.
 * Errors are rt_code_t codes with a message in rt_error_t; a request the
 * daemon refused returns its code (RT_EINVALID_RAY, RT_EBUSY, ...), and the
 * connection stays usable unless the code is RT_EIO or RT_EPROTOCOL. */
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

typedef struct rt_client rt_client_t;

/* Connects to a daemon's Unix socket. NULL with err on failure; free with
 * rt_client_close. */
rt_client_t *rt_client_connect(const char *socket_path, rt_error_t *err);

/* Connects over TCP to host (an IP address or name) and port. */
rt_client_t *rt_client_connect_tcp(const char *host, int port, rt_error_t *err);

/* Closes the connection and frees c. NULL is allowed. */
void rt_client_close(rt_client_t *c);

/* Sends one build request (the rays are copied onto the socket before it
 * returns) and gives its request id. */
rt_code_t rt_client_send_build(rt_client_t *c, const rt_batch_t *batch,
                               const rt_options_t *opt, uint32_t *request_id,
                               rt_error_t *err);

/* Receives the next answer, in request order: a tree in *out (free it with
 * rt_tree_free), or the daemon's refusal as its code and message. The
 * answer's request id goes to *request_id when not NULL. */
rt_code_t rt_client_recv_build(rt_client_t *c, uint32_t *request_id,
                               rt_tree_t *out, rt_error_t *err);

/* Sends one request and waits for its answer. */
rt_code_t rt_client_build(rt_client_t *c, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err);

/* A round trip with no work: RT_EOK when the daemon answers. */
rt_code_t rt_client_ping(rt_client_t *c, rt_error_t *err);

/* Reads one counter of the daemon's stats by name ("builds",
 * "limit_rays", ...); RT_EINVALID_ARGUMENT when there is no such one. */
rt_code_t rt_client_stat(rt_client_t *c, const char *name, uint64_t *value,
                         rt_error_t *err);

/* The daemon's device name, into buf. */
rt_code_t rt_client_device(rt_client_t *c, char *buf, size_t len,
                           rt_error_t *err);

#ifdef __cplusplus
}
#endif

#endif
