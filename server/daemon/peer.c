#include "server/daemon/peer.h"

#include <netinet/in.h>
#include <string.h>
#include <sys/socket.h>

void rt_peer_identify(rt_peer_t *p, uv_stream_t *stream, int is_unix) {
  memset(p, 0, sizeof(*p));
  uv_os_fd_t fd;
  if (uv_fileno((uv_handle_t *)stream, &fd) < 0)
    return;
  if (is_unix) {
    struct ucred cred;
    socklen_t len = sizeof(cred);
    if (getsockopt(fd, SOL_SOCKET, SO_PEERCRED, &cred, &len) == 0) {
      p->kind = RT_PEER_UID;
      p->uid = (uint32_t)cred.uid;
    }
    return;
  }
  struct sockaddr_storage sa;
  int len = sizeof(sa);
  if (uv_tcp_getpeername((uv_tcp_t *)stream, (struct sockaddr *)&sa, &len) < 0)
    return;
  if (sa.ss_family == AF_INET) {
    p->kind = RT_PEER_IPV4;
    memcpy(p->addr, &((struct sockaddr_in *)&sa)->sin_addr, 4);
  } else if (sa.ss_family == AF_INET6) {
    p->kind = RT_PEER_IPV6;
    memcpy(p->addr, &((struct sockaddr_in6 *)&sa)->sin6_addr, 16);
  }
}

int rt_peer_same(const rt_peer_t *a, const rt_peer_t *b) {
  if (a->kind != b->kind || a->kind == RT_PEER_NONE)
    return 0;
  if (a->kind == RT_PEER_UID)
    return a->uid == b->uid;
  return memcmp(a->addr, b->addr, a->kind == RT_PEER_IPV4 ? 4 : 16) == 0;
}
