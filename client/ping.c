/* raytree-ping: exits 0 when the daemon answers a Ping, 1 otherwise (with
 * why on stderr). The container health check. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "raytree_client.h"

int main(int argc, char **argv) {
  const char *path = NULL, *tcp = NULL;
  for (int i = 1; i + 1 < argc; i += 2) {
    if (!strcmp(argv[i], "--socket"))
      path = argv[i + 1];
    else if (!strcmp(argv[i], "--tcp"))
      tcp = argv[i + 1];
  }
  if (!path == !tcp) {
    fprintf(stderr, "usage: raytree-ping --socket PATH | --tcp HOST:PORT\n");
    return 2;
  }
  rt_error_t err;
  rt_client_t *c;
  if (path)
    c = rt_client_connect(path, &err);
  else {
    char host[256];
    const char *colon = strrchr(tcp, ':');
    size_t len = colon ? (size_t)(colon - tcp) : 0;
    if (!colon || len >= sizeof(host)) {
      fprintf(stderr, "raytree-ping: --tcp takes HOST:PORT\n");
      return 2;
    }
    memcpy(host, tcp, len);
    host[len] = '\0';
    c = rt_client_connect_tcp(host, atoi(colon + 1), &err);
  }
  if (c == NULL || rt_client_ping(c, &err) != RT_EOK) {
    fprintf(stderr, "raytree-ping: %s\n", err.msg);
    rt_client_close(c);
    return 1;
  }
  rt_client_close(c);
  return 0;
}
