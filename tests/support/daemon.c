#include "tests/support/daemon.h"

#include <errno.h>
#include <fcntl.h>
#include <libgen.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "proto/util.h"
#include "raytree/client.h"

static char daemon_path[4096] = "build/raytreed";

void rt_sibling_path(const char *argv0, const char *name, char *buf,
                     size_t len) {
  char tmp[4096];
  snprintf(tmp, sizeof(tmp), "%s", argv0);
  const char *dir = dirname(tmp);
  if (strlen(dir) + strlen(name) + 2 > len) {
    snprintf(buf, len, "%s", name);
    return;
  }
  sprintf(buf, "%s/%s", dir, name);
}

void rt_daemon_locate(const char *argv0) {
  rt_sibling_path(argv0, "raytreed", daemon_path, sizeof(daemon_path));
}

void rt_daemon_log(const rt_daemon_t *d, char *buf, size_t len) {
  buf[0] = '\0';
  FILE *f = fopen(d->log, "r");
  if (f) {
    size_t n = fread(buf, 1, len - 1, f);
    buf[n] = '\0';
    fclose(f);
  }
}

/* The child: its output to d->log, its environment, then exec. */
static void exec_daemon(const rt_daemon_t *d, const rt_daemon_opts_t *o,
                        const char *const *argv) {
  prctl(PR_SET_PDEATHSIG, SIGKILL); /* never outlive a failed test */
  int fd = open(d->log, O_WRONLY | O_CREAT | O_TRUNC, 0600);
  dup2(fd, 1);
  dup2(fd, 2);
  for (int i = 0; o->env && o->env[i]; i++)
    putenv((char *)o->env[i]);
  execvp(argv[0], (char *const *)argv);
  _exit(127);
}

int rt_daemon_start_opts(rt_daemon_t *d, const rt_daemon_opts_t *o,
                         const char *const *extra) {
  static const rt_daemon_opts_t none = {0};
  o = o ? o : &none;
  memset(d, 0, sizeof(*d));
  snprintf(d->dir, sizeof(d->dir), "/tmp/raytree-test-XXXXXX");
  if (mkdtemp(d->dir) == NULL)
    return -1;
  if (o->socket)
    snprintf(d->socket, sizeof(d->socket), "%s", o->socket);
  else
    snprintf(d->socket, sizeof(d->socket), "%s/rt.sock", d->dir);
  snprintf(d->log, sizeof(d->log), "%s/stderr", d->dir);
  const char *argv[80];
  int argc = 0;
  for (int i = 0; o->wrapper && o->wrapper[i] && argc < 8; i++)
    argv[argc++] = o->wrapper[i];
  argv[argc++] = daemon_path;
  argv[argc++] = "--socket";
  argv[argc++] = d->socket;
  /* Tests start many daemons: no 1M-ray warm-up for each (a test's own
   * --warm-rays, later on the line, wins). */
  argv[argc++] = "--warm-rays";
  argv[argc++] = "0";
  for (int i = 0; extra && extra[i] && argc < 78; i++)
    argv[argc++] = extra[i];
  argv[argc] = NULL;
  d->pid = fork();
  if (d->pid == 0)
    exec_daemon(d, o, argv);
  double t0 = rt_now_s();
  while (rt_now_s() - t0 < 120) {
    char buf[4096];
    rt_daemon_log(d, buf, sizeof(buf));
    char *ready = strstr(buf, "raytreed: ready");
    if (ready) {
      char *tcp = strstr(ready, " tcp=");
      if (tcp) {
        char *colon = strchr(tcp + 5, ' ');
        while (colon > tcp && *colon != ':')
          colon--;
        d->tcp_port = atoi(colon + 1);
      }
      return 0;
    }
    int status;
    if (waitpid(d->pid, &status, WNOHANG) == d->pid) {
      fprintf(stderr, "raytreed exited before ready:\n%s\n", buf);
      d->pid = 0;
      return -1;
    }
    usleep(10000);
  }
  fprintf(stderr, "raytreed did not print its ready line in 120 s\n");
  return -1;
}

int rt_daemon_start(rt_daemon_t *d, const char *const *extra) {
  return rt_daemon_start_opts(d, NULL, extra);
}

int rt_daemon_wait_exit(rt_daemon_t *d, double timeout_s) {
  double t0 = rt_now_s();
  int status;
  while (rt_now_s() - t0 < timeout_s) {
    if (waitpid(d->pid, &status, WNOHANG) == d->pid) {
      d->pid = 0;
      return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    }
    usleep(5000);
  }
  return -1;
}

long rt_daemon_status_kb(const rt_daemon_t *d, const char *field) {
  char path[64], line[256];
  snprintf(path, sizeof(path), "/proc/%d/status", (int)d->pid);
  FILE *f = fopen(path, "r");
  long kb = -1;
  size_t n = strlen(field);
  while (f && fgets(line, sizeof(line), f))
    if (strncmp(line, field, n) == 0 && line[n] == ':')
      kb = atol(line + n + 1);
  if (f)
    fclose(f);
  return kb;
}

int rt_daemon_stop(rt_daemon_t *d, int signum) {
  int rc = 0;
  if (d->pid > 0) { /* 0: it has exited already */
    kill(d->pid, signum);
    rc = rt_daemon_wait_exit(d, 60);
    if (rc < 0) {
      int status;
      kill(d->pid, SIGKILL);
      waitpid(d->pid, &status, 0);
    }
  }
  if (rc != 0) {
    char buf[8192];
    rt_daemon_log(d, buf, sizeof(buf));
    fprintf(stderr, "raytreed exit status %d; its stderr:\n%s\n", rc, buf);
  }
  char cmd[400];
  snprintf(cmd, sizeof(cmd), "rm -rf '%s'", d->dir);
  if (system(cmd) != 0)
    fprintf(stderr, "cannot remove %s\n", d->dir);
  return rc;
}

int rt_daemon_command(const char *args, char *out, size_t len) {
  char cmd[8192];
  snprintf(cmd, sizeof(cmd), "'%s' %s 2>&1", daemon_path, args);
  FILE *p = popen(cmd, "r");
  if (p == NULL)
    return -1;
  size_t n = fread(out, 1, len - 1, p);
  out[n] = '\0';
  int status = pclose(p);
  return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
}

int rt_daemon_raw_connect(const rt_daemon_t *d) {
  int fd = socket(AF_UNIX, SOCK_STREAM, 0);
  struct sockaddr_un sa = {0};
  sa.sun_family = AF_UNIX;
  if (strlen(d->socket) >= sizeof(sa.sun_path)) {
    close(fd);
    return -1;
  }
  memcpy(sa.sun_path, d->socket, strlen(d->socket) + 1);
  if (connect(fd, (struct sockaddr *)&sa, sizeof(sa)) < 0) {
    close(fd);
    return -1;
  }
  return fd;
}

uint64_t rt_daemon_stat(const rt_daemon_t *d, const char *name) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect(d->socket, &err);
  uint64_t v = UINT64_MAX;
  if (c == NULL)
    return v;
  if (rt_client_stat(c, name, &v, &err) != RT_EOK)
    v = UINT64_MAX;
  rt_client_close(c);
  return v;
}

uint64_t rt_daemon_wait_stat(const rt_daemon_t *d, const char *name,
                             uint64_t min, double timeout_s) {
  double t0 = rt_now_s();
  uint64_t v;
  while ((v = rt_daemon_stat(d, name)) < min || v == UINT64_MAX) {
    if (rt_now_s() - t0 > timeout_s)
      break;
    usleep(5000);
  }
  return v;
}

int rt_daemon_wait_requests(const rt_daemon_t *d, uint64_t n,
                            double timeout_s) {
  double t0 = rt_now_s();
  uint64_t base = rt_daemon_stat(d, "requests"), polls = 1;
  if (base == UINT64_MAX)
    return -1;
  /* base counted the frames read so far and that first poll itself. */
  for (;;) {
    uint64_t v = rt_daemon_stat(d, "requests");
    polls++;
    if (v != UINT64_MAX && v - polls >= n)
      return 0;
    if (rt_now_s() - t0 > timeout_s)
      return -1;
    usleep(5000);
  }
}

/* One Stats request over fd, an open raw connection: its connections
 * (the daemon's own count of open connections, fd's included) and queue
 * depth. 0, or -1 when no Stats answer came. */
static int stats_on(int fd, uint32_t *connections, uint32_t *queue_depth) {
  static uint32_t id = 1u << 30; /* apart from the tests' own ids */
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, RT_MSG_STATS_REQUEST, ++id, 0, 0};
  rt_frame_header_write(hdr, &h);
  if (rt_raw_write(fd, hdr, sizeof(hdr)) < 0 ||
      rt_raw_read_exact(fd, hdr, sizeof(hdr)) < 0 ||
      rt_frame_header_read(hdr, &h, NULL) != RT_EOK || h.type != RT_MSG_STATS ||
      h.data_len != 0 || h.meta_len > (64u << 20))
    return -1;
  uint8_t *meta = malloc(h.meta_len ? h.meta_len : 1);
  if (meta == NULL || rt_raw_read_exact(fd, meta, h.meta_len) < 0) {
    free(meta);
    return -1;
  }
  Raytree__Stats *m = raytree__stats__unpack(NULL, h.meta_len, meta);
  free(meta);
  if (m == NULL)
    return -1;
  *connections = m->connections;
  if (queue_depth)
    *queue_depth = m->queue_depth;
  raytree__stats__free_unpacked(m, NULL);
  return 0;
}

uint64_t rt_daemon_open_conns(const rt_daemon_t *d) {
  /* One answer, one moment: the daemon's own count, less the asker. (Two
   * counters read over two connections disagreed whenever the first
   * asker's close landed between them.) */
  int fd = rt_daemon_raw_connect(d);
  uint32_t n = 0;
  int rc = fd >= 0 ? stats_on(fd, &n, NULL) : -1;
  if (fd >= 0)
    close(fd);
  return rc == 0 && n > 0 ? n - 1 : UINT64_MAX;
}

int rt_daemon_wait_conns(const rt_daemon_t *d, int fd, uint32_t n,
                         double timeout_s) {
  double t0 = rt_now_s();
  for (;;) {
    uint32_t conns = 0, depth = 0;
    int own = fd < 0 ? rt_daemon_raw_connect(d) : fd;
    int rc = own >= 0 ? stats_on(own, &conns, &depth) : -1;
    if (own >= 0 && own != fd)
      close(own);
    if (rc == 0 && conns == n + 1 && depth == 0)
      return 0;
    if (rt_now_s() - t0 > timeout_s) {
      fprintf(stderr,
              "raytreed still counts %u connections (want %u) and %u "
              "queued builds after %.0f s\n",
              conns ? conns - 1 : 0, n, depth, timeout_s);
      return -1;
    }
    usleep(5000);
  }
}
