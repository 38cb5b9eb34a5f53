/* The daemon's loop: listeners on a Unix socket and optionally TCP, the
 * device queue, signals, systemd's readiness protocol and the timeout
 * tick. It owns the daemon's lifecycle: start, the signal, the check that
 * shutdown is complete (maybe_finish) and the socket file. */
#include <dirent.h>
#include <errno.h>
#include <malloc.h>
#include <pthread.h>
#include <signal.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include "proto/util.h"
#include "server/daemon/log.h"
#include "server/daemon/server.h"

void rt_block_signals(int block) {
  sigset_t set;
  sigemptyset(&set);
#define XX(sig, action) sigaddset(&set, sig);
  RT_SIGNAL_MAP(XX)
#undef XX
  pthread_sigmask(block ? SIG_BLOCK : SIG_UNBLOCK, &set, NULL);
}

/* Tells systemd (Type=notify) how the daemon stands, when $NOTIFY_SOCKET
 * names its datagram socket ("@..." for an abstract one); else nothing. */
static void notify_systemd(const char *state) {
  const char *path = getenv("NOTIFY_SOCKET");
  struct sockaddr_un sa = {0};
  size_t n = path ? strlen(path) : 0;
  if (n == 0 || n >= sizeof(sa.sun_path) || (path[0] != '/' && path[0] != '@'))
    return;
  sa.sun_family = AF_UNIX;
  memcpy(sa.sun_path, path, n);
  if (sa.sun_path[0] == '@')
    sa.sun_path[0] = '\0';
  int fd = socket(AF_UNIX, SOCK_DGRAM | SOCK_CLOEXEC, 0);
  if (fd < 0)
    return;
  char msg[256];
  int len = snprintf(msg, sizeof(msg), "%s\nMAINPID=%d", state, (int)getpid());
  if (sendto(fd, msg, (size_t)len, MSG_NOSIGNAL, (struct sockaddr *)&sa,
             (socklen_t)(offsetof(struct sockaddr_un, sun_path) + n)) < 0)
    rt_log(RT_LOG_WARN, "cannot notify systemd at %s: %s", path,
           strerror(errno));
  close(fd);
}

/* Accepting failed, most often for want of file descriptors (libuv then
 * closes the pending connection): say so, at most once a second. */
static void accept_failed(rt_server_t *s, int status) {
  s->stats.counter[RT_STAT_accept_failed]++;
  s->accept_failures++;
  uint64_t now = uv_hrtime();
  if (s->accept_logged_ns != 0 && now - s->accept_logged_ns < 1000000000ull)
    return;
  rt_log(RT_LOG_ERROR,
         "refused %u connection%s: cannot accept: %s: raise the open-file "
         "limit (ulimit -n, LimitNOFILE=) or lower --max-connections",
         s->accept_failures, s->accept_failures == 1 ? "" : "s",
         uv_strerror(status));
  s->accept_failures = 0;
  s->accept_logged_ns = now;
}

static void on_connection(uv_stream_t *listener, int status) {
  rt_server_t *s = listener->data;
  if (s->stopping)
    return;
  if (status < 0) {
    accept_failed(s, status);
    return;
  }
  rt_conn_accept(s, listener, listener == (uv_stream_t *)&s->unix_listener);
}

static void on_tick(uv_timer_t *t) {
  rt_server_t *s = t->data;
  rt_conn_check_timeouts(s, uv_hrtime());
}

static void maybe_finish(rt_server_t *s);

static const char *signal_name(int signum) {
#define XX(sig, action)                                                        \
  if (signum == sig)                                                           \
    return #sig;
  RT_SIGNAL_MAP(XX)
#undef XX
  return "a signal";
}

/* STOP: stop accepting, answer what was accepted, exit 0. A second one
 * changes nothing. IGNORE: a line in the log, nothing else (the log is
 * stderr, with nothing to reopen). */
static void on_signal(uv_signal_t *sig, int signum) {
  rt_server_t *s = sig->data;
  int stop = 0;
#define XX(name, action)                                                       \
  if (signum == name)                                                          \
    stop = RT_SIGNAL_##action;
  RT_SIGNAL_MAP(XX)
#undef XX
  if (!stop) {
    rt_log(RT_LOG_INFO, "%s: ignored (stop raytreed with SIGTERM)",
           signal_name(signum));
    return;
  }
  if (s->stopping)
    return;
  rt_log(RT_LOG_INFO, "%s: answering %u accepted requests, then exiting",
         signal_name(signum), rt_conn_owed(s));
  notify_systemd("STOPPING=1");
  s->stopping = 1;
  uv_close((uv_handle_t *)&s->unix_listener, NULL);
  if (s->have_tcp)
    uv_close((uv_handle_t *)&s->tcp_listener, NULL);
  rt_conn_begin_shutdown(s);
  maybe_finish(s);
}

/* The lifecycle's one check, called after every change that can end it (the
 * signal, a connection freed, a build done): once stopping, with no
 * connection left and the device idle, shutdown is complete. */
static void maybe_finish(rt_server_t *s) {
  if (!s->stopping || s->finished || s->live_conns > 0 ||
      rt_queue_depth(&s->queue) > 0)
    return;
  s->finished = 1;
  /* Closing the handles restores the default action: block the signals
   * in this thread, the only one that takes them (rt_block_signals), so a
   * second SIGTERM stays pending and cannot cut the orderly exit short. */
  rt_block_signals(1);
  for (int i = 0; i < RT_N_SIGNALS; i++)
    uv_close((uv_handle_t *)&s->signals[i], NULL);
  uv_close((uv_handle_t *)&s->tick, NULL);
  rt_queue_stop(&s->queue);
}

/* Removes the socket file if it is still the one this daemon bound: a
 * successor may have bound the path since. */
static void unlink_own_socket(rt_server_t *s) {
  struct stat st;
  if (s->sock_bound && stat(s->cfg.socket, &st) == 0 &&
      st.st_dev == s->sock_dev && st.st_ino == s->sock_ino)
    unlink(s->cfg.socket);
  s->sock_bound = 0;
}

/* Refuses a path that is not a socket or that a live daemon answers on;
 * a stale socket file (nobody listening) is removed. 0 or -1. */
static int clear_stale_socket(const char *path, struct sockaddr_un *sa) {
  struct stat st;
  if (stat(path, &st) != 0)
    return 0;
  if (!S_ISSOCK(st.st_mode)) {
    fprintf(stderr,
            "raytreed: %s exists and is not a socket: choose another "
            "--socket\n",
            path);
    return -1;
  }
  int fd = socket(AF_UNIX, SOCK_STREAM, 0);
  int live = fd >= 0 && connect(fd, (struct sockaddr *)sa, sizeof(*sa)) == 0;
  if (fd >= 0)
    close(fd);
  if (live) {
    fprintf(stderr,
            "raytreed: another daemon listens on %s: stop it or choose "
            "another --socket\n",
            path);
    return -1;
  }
  unlink(path);
  return 0;
}

/* Binds the Unix socket itself and hands libuv the descriptor, so libuv
 * never unlinks the path (it would at the signal, not at exit); the
 * socket file's identity is kept for unlink_own_socket. */
static int bind_unix(rt_server_t *s) {
  const char *path = s->cfg.socket;
  struct sockaddr_un sa = {0};
  if (strlen(path) >= sizeof(sa.sun_path)) {
    fprintf(stderr,
            "raytreed: socket path %s is longer than %zu bytes: choose a "
            "shorter --socket\n",
            path, sizeof(sa.sun_path) - 1);
    return -1;
  }
  sa.sun_family = AF_UNIX;
  strcpy(sa.sun_path, path);
  if (clear_stale_socket(path, &sa) < 0)
    return -1;
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  /* The socket is born with --socket-mode's permissions or fewer: no window
   * in which the umask's wider ones let others connect. */
  mode_t old_umask = umask(0777 & ~s->cfg.socket_mode);
  int r = fd < 0                                             ? -errno
          : bind(fd, (struct sockaddr *)&sa, sizeof(sa)) < 0 ? -errno
                                                             : 0;
  umask(old_umask);
  struct stat st;
  if (r == 0 && stat(path, &st) == 0) {
    s->sock_bound = 1;
    s->sock_dev = st.st_dev;
    s->sock_ino = st.st_ino;
  }
  if (r == 0 && chmod(path, s->cfg.socket_mode) < 0)
    r = -errno;
  if (r == 0)
    r = uv_pipe_init(s->loop, &s->unix_listener, 0);
  if (r == 0 && (r = uv_pipe_open(&s->unix_listener, fd)) == 0)
    fd = -1; /* the handle owns it now */
  if (r == 0)
    r = uv_listen((uv_stream_t *)&s->unix_listener, 128, on_connection);
  if (r < 0) {
    fprintf(stderr, "raytreed: cannot listen on %s: %s\n", path,
            uv_strerror(r));
    if (fd >= 0)
      close(fd);
    return -1;
  }
  s->unix_listener.data = s;
  return 0;
}

/* Binds --tcp [HOST:]PORT; without a host, loopback. */
static int bind_tcp(rt_server_t *s) {
  char host[96];
  int port;
  if (rt_parse_hostport(s->cfg.tcp, "127.0.0.1", host, sizeof(host), &port) <
      0) {
    fprintf(stderr, "raytreed: --tcp takes [HOST:]PORT, got '%s'\n",
            s->cfg.tcp);
    return -1;
  }
  struct sockaddr_storage addr;
  int r = strchr(host, ':')
              ? uv_ip6_addr(host, port, (struct sockaddr_in6 *)&addr)
              : uv_ip4_addr(host, port, (struct sockaddr_in *)&addr);
  if (r < 0) {
    fprintf(stderr, "raytreed: --tcp host '%s' is not an IP address\n", host);
    return -1;
  }
  if ((r = uv_tcp_init(s->loop, &s->tcp_listener)) < 0 ||
      (r = uv_tcp_bind(&s->tcp_listener, (struct sockaddr *)&addr, 0)) < 0 ||
      (r = uv_listen((uv_stream_t *)&s->tcp_listener, 128, on_connection)) <
          0) {
    fprintf(stderr, "raytreed: cannot listen on TCP %s: %s\n", s->cfg.tcp,
            uv_strerror(r));
    return -1;
  }
  s->tcp_listener.data = s;
  s->have_tcp = 1;
  struct sockaddr_storage bound;
  int len = sizeof(bound);
  uv_tcp_getsockname(&s->tcp_listener, (struct sockaddr *)&bound, &len);
  char ip[64] = "?";
  int bport = 0;
  if (bound.ss_family == AF_INET6) {
    uv_ip6_name((struct sockaddr_in6 *)&bound, ip, sizeof(ip));
    bport = ntohs(((struct sockaddr_in6 *)&bound)->sin6_port);
    snprintf(s->tcp_name, sizeof(s->tcp_name), "[%s]:%d", ip, bport);
  } else {
    uv_ip4_name((struct sockaddr_in *)&bound, ip, sizeof(ip));
    bport = ntohs(((struct sockaddr_in *)&bound)->sin_port);
    snprintf(s->tcp_name, sizeof(s->tcp_name), "%s:%d", ip, bport);
  }
  return 0;
}

static int submit_build(rt_dispatch_t *d, rt_job_t *job) {
  rt_server_t *s = d->data;
  return rt_queue_push(&s->queue, job);
}

static unsigned queue_depth(rt_dispatch_t *d) {
  rt_server_t *s = d->data;
  return rt_queue_depth(&s->queue);
}

/* Every other thread (the device thread, the OpenCL runtime's) was made
 * with these signals blocked: only this thread takes them. They go in after
 * the engine opened, since libLLVM (loaded by PoCL) installs its own
 * handlers then, and first of all, so a signal that came during start-up
 * (still pending) is handled, not fatal, once unblocked. */
/* Signals whose default action kills and that none of RT_SIGNAL_MAP's
 * handlers take, ignored where nobody (a library) has a handler for them:
 * the real-time signals a timer_create(SIGEV_SIGNAL) or a profiler may
 * send, and SIGSTKFLT. */
static void ignore_if_default(int sig) {
  struct sigaction now;
  if (sigaction(sig, NULL, &now) == 0 && now.sa_handler == SIG_DFL &&
      !(now.sa_flags & SA_SIGINFO))
    signal(sig, SIG_IGN);
}

static void start_signals(rt_server_t *s) {
  signal(SIGPIPE, SIG_IGN); /* a vanished client is an error code, not death */
  ignore_if_default(SIGSTKFLT);
  for (int sig = SIGRTMIN; sig <= SIGRTMAX; sig++)
    ignore_if_default(sig);
  int i = 0;
#define XX(sig, action)                                                        \
  uv_signal_init(s->loop, &s->signals[i]);                                     \
  s->signals[i].data = s;                                                      \
  uv_signal_start(&s->signals[i++], on_signal, sig);
  RT_SIGNAL_MAP(XX)
#undef XX
  rt_block_signals(0);
}

/* libuv starts its thread pool (which unmaps shared-memory regions,
 * shm.c) at the first work request, and its threads inherit the signal
 * mask of the thread that made it: start it now, while this thread still
 * blocks the signals of RT_SIGNAL_MAP, so they reach the loop thread
 * alone. */
static void pool_noop(uv_work_t *req) {
  (void)req;
}
static void pool_started(uv_work_t *req, int status) {
  (void)req, (void)status;
}

static void start_pool(rt_server_t *s) {
  static uv_work_t first;
  uv_queue_work(s->loop, &first, pool_noop, pool_started);
}

/* The tick that checks timeouts: a quarter of the shortest one, 5 ms to
 * 1 s. */
static void start_tick(rt_server_t *s) {
  const rt_config_t *cfg = &s->cfg;
  double shortest = cfg->idle_timeout;
  if (cfg->slow_timeout < shortest)
    shortest = cfg->slow_timeout;
  if (cfg->frame_timeout < shortest)
    shortest = cfg->frame_timeout;
  uint64_t every_ms = (uint64_t)(shortest * 1e3 / 4);
  if (every_ms < 5)
    every_ms = 5;
  if (every_ms > 1000)
    every_ms = 1000;
  uv_timer_init(s->loop, &s->tick);
  s->tick.data = s;
  uv_timer_start(&s->tick, on_tick, every_ms, every_ms);
}

/* What RLIMIT_AS still allows a build to use: the limit less the size the
 * process maps now (/proc/self/statm), UINT64_MAX when unlimited. PoCL
 * allocates lazily and aborts when memory runs out inside a launch, so the
 * daemon refuses builds that would not fit. The engine's buffers, kept
 * mapped for the next build, count as room (a build's estimate already
 * includes them), or a build that just succeeded would be refused from
 * then on. The heap's free bytes go to *heap_free: they serve a build's
 * host arrays (rt_malloc_keep keeps freed memory mapped), but not the
 * engine's large buffers, which it maps itself (dispatch.c weighs them). */
static uint64_t memory_left(rt_dispatch_t *d, uint64_t *heap_free) {
  rt_server_t *s = d->data;
  struct rlimit lim;
  if (getrlimit(RLIMIT_AS, &lim) < 0 || lim.rlim_cur == RLIM_INFINITY)
    return UINT64_MAX;
  unsigned long pages = 0;
  FILE *f = fopen("/proc/self/statm", "r");
  if (f == NULL)
    return UINT64_MAX;
  int ok = fscanf(f, "%lu", &pages) == 1;
  fclose(f);
  uint64_t mapped = ok ? (uint64_t)pages * (uint64_t)sysconf(_SC_PAGESIZE) : 0;
  uint64_t reusable = rt_queue_engine_held(&s->queue);
  mapped = mapped > reusable ? mapped - reusable : 0;
  *heap_free = (uint64_t)mallinfo2().fordblks;
  /* Room for the loop's own allocations besides the build. */
  uint64_t reserve = 32ull << 20;
  return lim.rlim_cur > mapped + reserve ? lim.rlim_cur - mapped - reserve : 0;
}

/* Connections the open-file limit leaves room for: the limit less the
 * descriptors open now and a few for the loop's own use. 0 when unknown. */
static unsigned fd_room(void) {
  struct rlimit lim;
  if (getrlimit(RLIMIT_NOFILE, &lim) < 0 || lim.rlim_cur == RLIM_INFINITY)
    return 0;
  DIR *dir = opendir("/proc/self/fd");
  if (dir == NULL)
    return 0;
  unsigned open_now = 0;
  while (readdir(dir) != NULL)
    open_now++;
  closedir(dir);
  uint64_t reserve = 16; /* accepting, the spare, logs, PoCL */
  return lim.rlim_cur > open_now + reserve
             ? (unsigned)(lim.rlim_cur - open_now - reserve)
             : 1;
}

int rt_server_start(rt_server_t *s, uv_loop_t *loop, rt_engine_t *engine,
                    const rt_config_t *cfg) {
  memset(s, 0, sizeof(*s));
  s->loop = loop;
  s->cfg = *cfg;
  s->engine = engine;
  s->stats.started = rt_now_s();
  s->on_settled = maybe_finish;
  s->dispatch =
      (rt_dispatch_t){.cfg = &s->cfg,
                      .stats = &s->stats,
                      .device_name = rt_engine_device_name(engine),
                      .device_is_gpu = rt_engine_device_is_gpu(engine),
                      .submit = submit_build,
                      .queue_depth = queue_depth,
                      .memory_left = memory_left,
                      .data = s};
  if (bind_unix(s) < 0 || (cfg->tcp && bind_tcp(s) < 0)) {
    unlink_own_socket(s); /* a failed start leaves no socket file */
    return -1;
  }
  int r = rt_queue_start(&s->queue, loop, engine, cfg->queue_depth,
                         rt_conn_job_done);
  if (r < 0) {
    fprintf(stderr, "raytreed: cannot start the device thread: %s\n",
            uv_strerror(r));
    unlink_own_socket(s);
    return -1;
  }
  s->queue.data = s;
  s->fd_room = fd_room();
  start_pool(s);
  start_signals(s);
  start_tick(s);
  /* The first line on stderr: scripts and tests wait for it. */
  fprintf(stderr, "raytreed: ready socket=%s%s%s device=\"%s\" max_rays=%u\n",
          cfg->socket, s->have_tcp ? " tcp=" : "",
          s->have_tcp ? s->tcp_name : "", rt_engine_device_name(engine),
          cfg->max_rays);
  notify_systemd("READY=1\nSTATUS=serving");
  return 0;
}

int rt_server_run(rt_server_t *s) {
  uv_run(s->loop, UV_RUN_DEFAULT);
  unlink_own_socket(s);
  int busy = uv_loop_close(s->loop);
  if (busy) {
    fprintf(stderr, "raytreed: handles left open at exit\n");
    return 1;
  }
  rt_log(RT_LOG_INFO, "stopped after %llu builds",
         (unsigned long long)s->stats.counter[RT_STAT_builds]);
  return 0;
}
