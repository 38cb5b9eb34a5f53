/* The daemon's loop: listeners on a Unix socket and optionally TCP, the
 * device queue, SIGTERM/SIGINT and the timeout tick. */
#include <errno.h>
#include <pthread.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <unistd.h>

#include "log.h"
#include "server.h"
#include "util.h"

void rt_block_signals(int block) {
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGTERM);
  sigaddset(&set, SIGINT);
  pthread_sigmask(block ? SIG_BLOCK : SIG_UNBLOCK, &set, NULL);
}

static void on_connection(uv_stream_t *listener, int status) {
  rt_server_t *s = listener->data;
  if (status < 0 || s->stopping)
    return;
  rt_conn_accept(s, listener);
}

static void on_tick(uv_timer_t *t) {
  rt_server_t *s = t->data;
  rt_conn_check_timeouts(s, uv_hrtime());
}

static void maybe_finish(rt_server_t *s);

static void on_signal(uv_signal_t *sig, int signum) {
  rt_server_t *s = sig->data;
  if (s->stopping)
    return;
  unsigned owed = rt_conn_owed(s);
  rt_log(RT_LOG_INFO, "%s: answering %u accepted requests, then exiting",
         signum == SIGTERM ? "SIGTERM" : "SIGINT", owed);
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
  uv_close((uv_handle_t *)&s->sigterm, NULL);
  uv_close((uv_handle_t *)&s->sigint, NULL);
  uv_close((uv_handle_t *)&s->tick, NULL);
  rt_queue_stop(&s->queue);
}

/* Binds the Unix socket; a stale socket file (nobody listening) is
 * replaced, a live one is an error. */
static int bind_unix(rt_server_t *s) {
  const char *path = s->cfg.socket;
  struct sockaddr_un sa;
  if (strlen(path) >= sizeof(sa.sun_path)) {
    fprintf(stderr,
            "raytreed: socket path %s is longer than %zu bytes: "
            "choose a shorter --socket\n",
            path, sizeof(sa.sun_path) - 1);
    return -1;
  }
  struct stat st;
  if (stat(path, &st) == 0) {
    if (!S_ISSOCK(st.st_mode)) {
      fprintf(stderr,
              "raytreed: %s exists and is not a socket: choose "
              "another --socket\n",
              path);
      return -1;
    }
    int fd = socket(AF_UNIX, SOCK_STREAM, 0);
    memset(&sa, 0, sizeof(sa));
    sa.sun_family = AF_UNIX;
    strcpy(sa.sun_path, path);
    int live = fd >= 0 && connect(fd, (struct sockaddr *)&sa, sizeof(sa)) == 0;
    if (fd >= 0)
      close(fd);
    if (live) {
      fprintf(stderr,
              "raytreed: another daemon listens on %s: stop it or "
              "choose another --socket\n",
              path);
      return -1;
    }
    unlink(path);
  }
  int r;
  /* The socket is born with --socket-mode's permissions or fewer: no window
   * in which the umask's wider ones let others connect. */
  mode_t old_umask = umask(0777 & ~s->cfg.socket_mode);
  if ((r = uv_pipe_init(s->loop, &s->unix_listener, 0)) < 0 ||
      (r = uv_pipe_bind(&s->unix_listener, path)) < 0) {
    umask(old_umask);
    fprintf(stderr, "raytreed: cannot bind %s: %s\n", path, uv_strerror(r));
    return -1;
  }
  umask(old_umask);
  s->unix_listener.data = s;
  if (chmod(path, s->cfg.socket_mode) < 0 ||
      (r = uv_listen((uv_stream_t *)&s->unix_listener, 128, on_connection)) <
          0) {
    fprintf(stderr, "raytreed: cannot listen on %s: %s\n", path,
            uv_strerror(r < 0 ? r : -errno));
    return -1;
  }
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

int rt_server_start(rt_server_t *s, uv_loop_t *loop, rt_engine_t *engine,
                    const rt_config_t *cfg) {
  memset(s, 0, sizeof(*s));
  s->loop = loop;
  s->cfg = *cfg;
  s->engine = engine;
  s->stats.started = rt_now_s();
  s->on_settled = maybe_finish;
  s->dispatch = (rt_dispatch_t){&s->cfg,
                                &s->stats,
                                rt_engine_device_name(engine),
                                rt_engine_device_is_gpu(engine),
                                0,
                                0,
                                submit_build,
                                queue_depth,
                                s};
  signal(SIGPIPE, SIG_IGN); /* a vanished client is an error code, not death */
  if (bind_unix(s) < 0 || (cfg->tcp && bind_tcp(s) < 0))
    return -1;
  int r = rt_queue_start(&s->queue, loop, engine, cfg->queue_depth,
                         rt_conn_job_done);
  if (r < 0) {
    fprintf(stderr, "raytreed: cannot start the device thread: %s\n",
            uv_strerror(r));
    return -1;
  }
  s->queue.data = s;
  /* Every other thread (the device thread, the OpenCL runtime's) was made
   * with SIGTERM and SIGINT blocked: only this thread takes them. The
   * handlers go in first, so a signal that came during start-up (still
   * pending) is handled, not fatal, once unblocked. */
  uv_signal_init(loop, &s->sigterm);
  uv_signal_init(loop, &s->sigint);
  s->sigterm.data = s->sigint.data = s;
  uv_signal_start(&s->sigterm, on_signal, SIGTERM);
  uv_signal_start(&s->sigint, on_signal, SIGINT);
  rt_block_signals(0);
  double shortest = cfg->idle_timeout < cfg->slow_timeout
                        ? cfg->idle_timeout
                        : cfg->slow_timeout;
  uint64_t every_ms = (uint64_t)(shortest * 1e3 / 4);
  if (every_ms < 5)
    every_ms = 5;
  if (every_ms > 1000)
    every_ms = 1000;
  uv_timer_init(loop, &s->tick);
  s->tick.data = s;
  uv_timer_start(&s->tick, on_tick, every_ms, every_ms);
  fprintf(stderr, "raytreed: ready socket=%s%s%s device=\"%s\" max_rays=%u\n",
          cfg->socket, s->have_tcp ? " tcp=" : "",
          s->have_tcp ? s->tcp_name : "", rt_engine_device_name(engine),
          cfg->max_rays);
  return 0;
}

int rt_server_run(rt_server_t *s) {
  uv_run(s->loop, UV_RUN_DEFAULT);
  unlink(s->cfg.socket);
  int busy = uv_loop_close(s->loop);
  if (busy) {
    fprintf(stderr, "raytreed: handles left open at exit\n");
    return 1;
  }
  rt_log(RT_LOG_INFO, "stopped after %llu builds",
         (unsigned long long)s->stats.counter[RT_STAT_builds]);
  return 0;
}
