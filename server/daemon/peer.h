/* Who is at the other end of a connection, for the per-peer connection
 * caps (--max-connections-per-uid, --max-connections-per-ip). */
#ifndef RT_PEER_H
#define RT_PEER_H

#include <stdint.h>
#include <uv.h>

typedef enum {
  RT_PEER_NONE = 0, /* unknown: no cap applies */
  RT_PEER_UID,      /* Unix socket: the user id from SO_PEERCRED */
  RT_PEER_IPV4,     /* TCP over IPv4: addr[0..4) */
  RT_PEER_IPV6      /* TCP over IPv6: addr */
} rt_peer_kind_t;

typedef struct {
  rt_peer_kind_t kind;
  uint32_t uid;     /* RT_PEER_UID */
  uint8_t addr[16]; /* RT_PEER_IPV4 / RT_PEER_IPV6, network order */
} rt_peer_t;

/* Fills p for an accepted stream: a uv_pipe_t when is_unix, else a
 * uv_tcp_t. Leaves RT_PEER_NONE when the system does not say. */
void rt_peer_identify(rt_peer_t *p, uv_stream_t *stream, int is_unix);

/* 1 when a and b are known and the same peer. */
int rt_peer_same(const rt_peer_t *a, const rt_peer_t *b);

#endif
