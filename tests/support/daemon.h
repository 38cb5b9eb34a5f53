/* Integration-test helpers: start the real raytreed on a socket in a fresh
 * temporary directory, wait for its ready line, stop it with SIGTERM. */
#ifndef RT_TEST_DAEMON_H
#define RT_TEST_DAEMON_H

#include <stddef.h>
#include <stdint.h>
#include <sys/types.h>

#include "tests/support/frames.h"

typedef struct {
  pid_t pid;        /* the daemon */
  char dir[256];    /* its temporary directory */
  char socket[300]; /* dir/rt.sock */
  char log[300];    /* dir/stderr: everything it printed */
  int tcp_port;     /* the bound TCP port, when --tcp was given */
} rt_daemon_t;

/* The raytreed beside this test program (argv0's folder). */
void rt_daemon_locate(const char *argv0);

/* The path of program `name` beside argv0 (the build folder), in buf. */
void rt_sibling_path(const char *argv0, const char *name, char *buf,
                     size_t len);

/* Starts raytreed --socket dir/rt.sock plus the NULL-terminated extra
 * arguments; waits up to 120 s for "raytreed: ready". 0 or -1. */
int rt_daemon_start(rt_daemon_t *d, const char *const *extra);

/* How to start one, beyond its flags; every field may be NULL. */
typedef struct {
  const char *socket;         /* the --socket path; NULL: dir/rt.sock */
  const char *const *wrapper; /* a command that runs raytreed, as prlimit
                                 does ({"prlimit", "--as=...", NULL}) */
  const char *const *env;     /* "NAME=VALUE" strings set for the daemon */
} rt_daemon_opts_t;

/* rt_daemon_start with opts. */
int rt_daemon_start_opts(rt_daemon_t *d, const rt_daemon_opts_t *opts,
                         const char *const *extra);

/* Waits up to timeout_s for d to exit by itself: its exit status (128 +
 * the signal when killed by one), or -1 when it is still running. */
int rt_daemon_wait_exit(rt_daemon_t *d, double timeout_s);

/* A line of /proc/PID/status of d in kB ("VmHWM", "VmRSS"), or -1. */
long rt_daemon_status_kb(const rt_daemon_t *d, const char *field);

/* Everything d printed so far, in buf (NUL-terminated). */
void rt_daemon_log(const rt_daemon_t *d, char *buf, size_t len);

/* Sends signum and waits up to 60 s; returns the exit status, or -1 when
 * it did not exit (it is then killed). Removes the directory. */
int rt_daemon_stop(rt_daemon_t *d, int signum);

/* Counter `name` of d's Stats, over a fresh connection; UINT64_MAX when
 * it cannot be read. */
uint64_t rt_daemon_stat(const rt_daemon_t *d, const char *name);

/* Polls counter `name` until it reaches at least `min`, for up to
 * timeout_s; returns its last value. Tests wait on this, not on sleeps. */
uint64_t rt_daemon_wait_stat(const rt_daemon_t *d, const char *name,
                             uint64_t min, double timeout_s);

/* Polls until d has read n frames whole besides the Stats requests of
 * this poll (nobody else may ask meanwhile); 0, or -1 after timeout_s. */
int rt_daemon_wait_requests(const rt_daemon_t *d, uint64_t n, double timeout_s);

/* Connections open on d, not counting the one that asks: the Stats
 * answer's `connections`, the daemon's own count. A connection a client
 * closed counts until the daemon has closed its end. UINT64_MAX when it
 * cannot be read. */
uint64_t rt_daemon_open_conns(const rt_daemon_t *d);

/* Polls until d counts exactly n open connections besides the asker and
 * no build queued or running, for up to timeout_s: 0, or -1 (said on
 * stderr). The asker is fd, a raw connection kept open by the caller
 * (so that asking opens and closes nothing), or with fd < 0 a fresh
 * connection each poll. Once it returns 0, every other connection's
 * descriptor is closed in the daemon: it counts a connection until libuv
 * has closed it. Tests wait on this, never on a fixed sleep. */
int rt_daemon_wait_conns(const rt_daemon_t *d, int fd, uint32_t n,
                         double timeout_s);

/* Runs raytreed with the shell words args (no daemon is started unless
 * they ask for one) and its output, stdout then stderr, into out; returns
 * its exit status, or -1. */
int rt_daemon_command(const char *args, char *out, size_t len);

/* A raw connection to d's socket, or -1. */
int rt_daemon_raw_connect(const rt_daemon_t *d);

#endif
