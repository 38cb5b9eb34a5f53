/* The few helpers every part of raytree uses: a monotonic clock, a median,
 * and the [HOST:]PORT parser of --tcp flags. The one home for them. */
#ifndef RT_UTIL_H
#define RT_UTIL_H

#include <stddef.h>

/* Seconds on CLOCK_MONOTONIC. */
double rt_now_s(void);

/* Seconds since *t, and *t moved to now: one phase's time of several
 * timed in a row. */
double rt_lap_s(double *t);

/* The median of v[0..n) (the mean of the middle two when n is even), NaN
 * when n is 0. Sorts v in place. */
double rt_median(double *v, size_t n);

/* Parses "[HOST:]PORT" ("7000", "127.0.0.1:7000", "[::1]:7000",
 * "localhost:7000") into host (default_host when none is named) and port.
 * Returns 0, or -1 when the port is not a number in 0..65535 or the host is
 * longer than host_len - 1. */
int rt_parse_hostport(const char *spec, const char *default_host, char *host,
                      size_t host_len, int *port);

/* Makes this process's malloc keep freed memory for the next batch: a
 * build frees its tree's arrays (several MB a million rays) at once, and
 * glibc's default trim gives them back to the kernel, so the next build
 * takes a page fault every 4 KiB it writes (1M rays: about 2 ms of 20);
 * and makes every thread share one arena, so that what one thread frees
 * another reuses. Called once at start-up by raytreed, and by the benchmarks so
 * that they measure the engine as the daemon runs it. */
void rt_malloc_keep(void);

#endif
