/* raytree-ping: exits 0 when the daemon answers a Ping, 1 otherwise (with
 * why on stderr). The container health check. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "raytree/client.h"
#include "util.h"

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
    int port;
    if (rt_parse_hostport(tcp, "127.0.0.1", host, sizeof(host), &port) < 0) {
      fprintf(stderr, "raytree-ping: --tcp takes [HOST:]PORT, got '%s'\n",
              tcp);
      return 2;
    }
    c = rt_client_connect_tcp(host, port, &err);
  }
  if (c == NULL || rt_client_ping(c, &err) != RT_EOK) {
    fprintf(stderr, "raytree-ping: %s\n", err.msg);
    rt_client_close(c);
    return 1;
  }
  rt_client_close(c);
  return 0;
}
