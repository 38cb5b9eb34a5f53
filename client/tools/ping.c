/* raytree-ping: exits 0 when the daemon answers a Ping within --timeout,
 * 1 otherwise (with why on stderr), 2 on bad flags. The container health
 * check. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "raytree/client.h"
#include "raytree/version.h"
#include "util.h"

#define DEFAULT_TIMEOUT_S 3.0

static void usage(FILE *f) {
  fprintf(f,
          "usage: raytree-ping [--socket PATH | --tcp [HOST:]PORT] "
          "[--timeout SECONDS]\n"
          "  --socket PATH       the daemon's Unix socket (default %s)\n"
          "  --tcp [HOST:]PORT   TCP instead (HOST defaults to 127.0.0.1)\n"
          "  --timeout SECONDS   give up after this long (default %g)\n"
          "  --help, --version\n"
          "Exits 0 when raytreed answers, 1 when it does not, 2 on bad "
          "flags.\n",
          RT_DEFAULT_SOCKET, DEFAULT_TIMEOUT_S);
}

int main(int argc, char **argv) {
  const char *path = NULL, *tcp = NULL;
  double timeout_s = DEFAULT_TIMEOUT_S;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      usage(stdout);
      return 0;
    }
    if (!strcmp(a, "--version")) {
      printf("raytree-ping %s\n", RT_VERSION);
      return 0;
    }
    if (strcmp(a, "--socket") && strcmp(a, "--tcp") && strcmp(a, "--timeout")) {
      fprintf(stderr, "raytree-ping: unknown option '%s' (see --help)\n", a);
      return 2;
    }
    if (v == NULL) {
      fprintf(stderr, "raytree-ping: %s needs a value (see --help)\n", a);
      return 2;
    }
    i++;
    if (!strcmp(a, "--socket"))
      path = v;
    else if (!strcmp(a, "--tcp"))
      tcp = v;
    else {
      char *end;
      timeout_s = strtod(v, &end);
      /* Under 1 ms it would round to 0 ms, which waits for ever. */
      if (*end || end == v || !(timeout_s >= 1e-3 && timeout_s < 86400)) {
        fprintf(stderr, "raytree-ping: --timeout takes seconds in 0.001 .. "
                        "86400, got '%s'\n",
                v);
        return 2;
      }
    }
  }
  if (path && tcp) {
    fprintf(stderr, "raytree-ping: give --socket or --tcp, not both\n");
    return 2;
  }
  int ms = (int)(timeout_s * 1e3 + 0.5);
  rt_error_t err;
  rt_client_t *c;
  if (tcp == NULL)
    c = rt_client_connect_timeout(path ? path : RT_DEFAULT_SOCKET, ms, &err);
  else {
    char host[256];
    int port;
    if (rt_parse_hostport(tcp, "127.0.0.1", host, sizeof(host), &port) < 0) {
      fprintf(stderr, "raytree-ping: --tcp takes [HOST:]PORT, got '%s'\n",
              tcp);
      return 2;
    }
    c = rt_client_connect_tcp_timeout(host, port, ms, &err);
  }
  if (c == NULL || rt_client_ping(c, &err) != RT_EOK) {
    fprintf(stderr, "raytree-ping: %s: %s\n", rt_code_name(err.code), err.msg);
    rt_client_close(c);
    return 1;
  }
  rt_client_close(c);
  return 0;
}
