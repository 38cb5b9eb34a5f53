#include "proto/util.h"

#include <malloc.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

double rt_now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

double rt_lap_s(double *t) {
  double now = rt_now_s(), d = now - *t;
  *t = now;
  return d;
}

static int cmp_double(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

double rt_median(double *v, size_t n) {
  if (n == 0)
    return NAN;
  qsort(v, n, sizeof(*v), cmp_double);
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

int rt_parse_hostport(const char *spec, const char *default_host, char *host,
                      size_t host_len, int *port) {
  const char *colon = strrchr(spec, ':');
  const char *port_s = colon ? colon + 1 : spec;
  const char *h = default_host;
  size_t len = strlen(default_host);
  if (colon) {
    h = spec;
    len = (size_t)(colon - spec);
    if (len >= 2 && spec[0] == '[' && colon[-1] == ']') /* [::1]:7000 */
      h++, len -= 2;
    if (len == 0)
      h = default_host, len = strlen(default_host);
  }
  if (len >= host_len)
    return -1;
  memcpy(host, h, len);
  host[len] = '\0';
  char *end;
  long p = strtol(port_s, &end, 10);
  if (*port_s < '0' || *port_s > '9' || *end != '\0' || p < 0 || p > 65535)
    return -1;
  *port = (int)p;
  return 0;
}

void rt_malloc_keep(void) {
  /* The largest mmap threshold glibc takes on 64-bit is 32 MiB; trimming
   * only past 512 MiB of free heap. One arena for every thread: raytreed
   * warms its engine up on the main thread and builds on its device
   * thread, whose own arena would otherwise start empty, so the first
   * answer paid a page fault every 4 KiB of its output again. */
  mallopt(M_MMAP_THRESHOLD, 32 << 20);
  mallopt(M_TRIM_THRESHOLD, 512 << 20);
  mallopt(M_ARENA_MAX, 1);
}
