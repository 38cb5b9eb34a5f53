#include "raytree/client.h"

#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "proto/codec.h"
#include "proto/frame.h"
#include "proto/raytree.pb-c.h"

/* Padding a daemon may put after the last array of a data section: more
 * is not a raytreed answer, and a client must not wait to skip it. */
#define MAX_TRAILING_DATA 4096
/* The data an Info, Stats, Pong or Error answer may carry (none today). */
#define MAX_SMALL_DATA (1u << 20)

/* A build in flight: what its answer must match. */
typedef struct {
  uint32_t n_rays;               /* rays sent */
  rt_region_t *region;           /* a shared-memory build's region, else NULL */
  uint64_t out_offset, out_size; /* and where its answer may lie */
  bool index_order;              /* leaf_order = index was asked for */
  unsigned want;                 /* its RT_WANT_* bits */
  bool separate;                 /* invalid = separate was asked for */
} sent_t;

struct rt_region {
  uint8_t *base; /* the client's mapping */
  size_t size;
  uint32_t id; /* the daemon's name for it */
};

struct rt_client {
  int fd;             /* the connection */
  int is_unix;        /* shared memory needs the Unix socket */
  uint32_t next_id;   /* id of the next request sent, counted up */
  uint32_t expect_id; /* id of the oldest request not yet answered */
  uint32_t in_flight; /* builds sent whose answers have not been read */
  sent_t *rays;       /* ring of the builds in flight, oldest at rays_head */
  uint32_t rays_cap, rays_head;
  int timeout_ms;   /* of each call; <= 0 waits for ever */
  double deadline;  /* of the call in progress, monotonic seconds */
  char broken[600]; /* why the connection is unusable; "" while usable */
};

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Starts a public call: clears err, refuses a broken connection and sets
 * the call's deadline. */
static rt_code_t begin(rt_client_t *c, rt_error_t *err) {
  rt_clear_error(err);
  if (c->broken[0])
    return rt_set_error(err, RT_EIO,
                        "the connection broke earlier (%s): close it and "
                        "connect again",
                        c->broken);
  c->deadline = c->timeout_ms > 0 ? now_s() + c->timeout_ms / 1e3 : 0;
  return RT_EOK;
}

/* Marks the connection unusable after a failure mid-frame: what it would
 * read next could be any part of any answer. Returns err's code. */
static rt_code_t broke(rt_client_t *c, rt_code_t code, rt_error_t *err) {
  snprintf(c->broken, sizeof(c->broken), "%s: %s", rt_code_name(code),
           err && err->msg[0] ? err->msg : "a failure mid-frame");
  shutdown(c->fd, SHUT_RDWR);
  return code;
}

/* Waits until fd is ready for `events` or the deadline passes. */
static rt_code_t wait_fd(rt_client_t *c, short events, const char *what,
                         rt_error_t *err) {
  for (;;) {
    int ms = -1;
    if (c->deadline > 0) {
      double left = c->deadline - now_s();
      if (left <= 0)
        return rt_set_error(err, RT_EIO,
                            "%s: the call did not complete within the %d ms "
                            "timeout, which runs from the call's start "
                            "(raise it: rt_client_set_timeout, --timeout)",
                            what, c->timeout_ms);
      ms = (int)(left * 1e3) + 1;
    }
    struct pollfd p = {c->fd, events, 0};
    int r = poll(&p, 1, ms);
    if (r > 0)
      return RT_EOK;
    if (r < 0 && errno != EINTR)
      return rt_set_error(err, RT_EIO, "%s: poll: %s", what, strerror(errno));
  }
}

static rt_code_t recv_head(rt_client_t *c, rt_frame_header_t *h, uint8_t **meta,
                           rt_error_t *err);

/* The daemon hung up while we sent: it may have refused the connection
 * first (an Error with request id 0: over a connection cap, out of
 * descriptors) and that refusal, waiting unread, says why and whether to
 * retry. Reads it within a short while; else the send's own error. */
static rt_code_t hung_up(rt_client_t *c, int send_errno, rt_error_t *err) {
  double deadline = c->deadline;
  c->deadline = now_s() + 0.2;
  rt_frame_header_t h = {0};
  uint8_t *meta = NULL;
  rt_error_t said;
  rt_code_t rc = recv_head(c, &h, &meta, &said);
  free(meta);
  c->deadline = deadline;
  if (h.type == RT_MSG_ERROR && h.request_id == 0 && rc != RT_EIO &&
      rc != RT_EPROTOCOL) {
    if (err)
      *err = said;
    return broke(c, rc, err);
  }
  rt_set_error(err, RT_EIO, "sending to raytreed: %s", strerror(send_errno));
  return broke(c, RT_EIO, err);
}

/* Writes iov; pass_fd (>= 0) travels with the first bytes that go
 * (SCM_RIGHTS). */
static rt_code_t write_all(rt_client_t *c, struct iovec *iov, int n,
                           int pass_fd, rt_error_t *err) {
  union {
    char buf[CMSG_SPACE(sizeof(int))];
    struct cmsghdr align;
  } ctl;
  while (n > 0) {
    /* MSG_NOSIGNAL: a daemon that hung up is an error code for the caller,
     * never a SIGPIPE that kills the renderer. MSG_DONTWAIT: poll bounds
     * every wait. */
    struct msghdr m = {0};
    m.msg_iov = iov;
    m.msg_iovlen = (size_t)(n > IOV_MAX ? IOV_MAX : n);
    if (pass_fd >= 0) {
      memset(&ctl, 0, sizeof(ctl));
      m.msg_control = ctl.buf;
      m.msg_controllen = sizeof(ctl.buf);
      struct cmsghdr *cm = CMSG_FIRSTHDR(&m);
      cm->cmsg_level = SOL_SOCKET;
      cm->cmsg_type = SCM_RIGHTS;
      cm->cmsg_len = CMSG_LEN(sizeof(int));
      memcpy(CMSG_DATA(cm), &pass_fd, sizeof(int));
    }
    ssize_t w = sendmsg(c->fd, &m, MSG_NOSIGNAL | MSG_DONTWAIT);
    if (w > 0)
      pass_fd = -1; /* it went with these bytes */
    if (w < 0) {
      if (errno == EINTR)
        continue;
      rt_code_t rc;
      if (errno == EAGAIN || errno == EWOULDBLOCK)
        rc = wait_fd(c, POLLOUT, "sending to raytreed", err);
      else if (errno == EPIPE || errno == ECONNRESET)
        return hung_up(c, errno, err);
      else
        rc = rt_set_error(err, RT_EIO, "sending to raytreed: %s",
                          strerror(errno));
      if (rc != RT_EOK)
        return rc;
      continue;
    }
    while (n > 0 && (size_t)w >= iov->iov_len) {
      w -= (ssize_t)iov->iov_len;
      iov++, n--;
    }
    if (n > 0) {
      iov->iov_base = (char *)iov->iov_base + w;
      iov->iov_len -= (size_t)w;
    }
  }
  return RT_EOK;
}

static rt_code_t read_all(rt_client_t *c, void *buf, size_t len,
                          rt_error_t *err) {
  char *p = buf;
  while (len > 0) {
    ssize_t r = recv(c->fd, p, len, MSG_DONTWAIT);
    if (r > 0) {
      p += r;
      len -= (size_t)r;
      continue;
    }
    if (r == 0)
      return rt_set_error(err, RT_EIO,
                          "reading from raytreed: the daemon closed the "
                          "connection");
    if (errno == EINTR)
      continue;
    if (errno != EAGAIN && errno != EWOULDBLOCK)
      return rt_set_error(err, RT_EIO, "reading from raytreed: %s",
                          strerror(errno));
    rt_code_t rc = wait_fd(c, POLLIN, "waiting for raytreed's answer", err);
    if (rc != RT_EOK)
      return rc;
  }
  return RT_EOK;
}

/* Reads and drops len bytes. */
static rt_code_t skip(rt_client_t *c, uint64_t len, rt_error_t *err) {
  char buf[4096];
  while (len > 0) {
    size_t n = len < sizeof(buf) ? (size_t)len : sizeof(buf);
    rt_code_t rc = read_all(c, buf, n, err);
    if (rc != RT_EOK)
      return rc;
    len -= n;
  }
  return RT_EOK;
}

/* Connects fd to sa within timeout_ms (<= 0: for ever); fd is left
 * blocking. */
static int connect_within(int fd, const struct sockaddr *sa, socklen_t len,
                          int timeout_ms) {
  int flags = fcntl(fd, F_GETFL);
  if (flags < 0 || fcntl(fd, F_SETFL, flags | O_NONBLOCK) < 0)
    return -1;
  int r = connect(fd, sa, len);
  if (r < 0 && errno == EINPROGRESS) {
    struct pollfd p = {fd, POLLOUT, 0};
    /* A deadline, as for every call: a signal does not restart it. */
    double deadline = now_s() + timeout_ms / 1e3;
    do {
      int ms = timeout_ms > 0 ? (int)((deadline - now_s()) * 1e3) + 1 : -1;
      r = poll(&p, 1, timeout_ms > 0 && ms < 0 ? 0 : ms);
    } while (r < 0 && errno == EINTR);
    int soerr = 0;
    socklen_t sl = sizeof(soerr);
    if (r == 0) {
      errno = ETIMEDOUT;
      r = -1;
    } else if (r > 0 &&
               getsockopt(fd, SOL_SOCKET, SO_ERROR, &soerr, &sl) == 0) {
      errno = soerr;
      r = soerr ? -1 : 0;
    } else
      r = -1;
  }
  int saved = errno;
  fcntl(fd, F_SETFL, flags);
  errno = saved;
  return r;
}

/* The client of a connected socket fd (closed when this fails). */
static rt_client_t *client_new(int fd, int is_unix, int timeout_ms,
                               rt_error_t *err) {
  rt_client_t *c = calloc(1, sizeof(*c));
  if (c == NULL) {
    close(fd);
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    return NULL;
  }
  c->fd = fd;
  c->is_unix = is_unix;
  c->next_id = c->expect_id = 1;
  c->timeout_ms = timeout_ms;
  rt_clear_error(err);
  return c;
}

rt_client_t *rt_client_connect_timeout(const char *path, int timeout_ms,
                                       rt_error_t *err) {
  struct sockaddr_un sa;
  if (strlen(path) >= sizeof(sa.sun_path)) {
    rt_set_error(err, RT_EINVALID_ARGUMENT,
                 "socket path %s is too long: at most %zu bytes", path,
                 sizeof(sa.sun_path) - 1);
    return NULL;
  }
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  memset(&sa, 0, sizeof(sa));
  sa.sun_family = AF_UNIX;
  strcpy(sa.sun_path, path);
  if (fd < 0 ||
      connect_within(fd, (struct sockaddr *)&sa, sizeof(sa), timeout_ms) < 0) {
    rt_set_error(err, RT_EIO,
                 "cannot connect to %s: %s (is raytreed running there?)", path,
                 strerror(errno));
    if (fd >= 0)
      close(fd);
    return NULL;
  }
  return client_new(fd, 1, timeout_ms, err);
}

rt_client_t *rt_client_connect(const char *path, rt_error_t *err) {
  return rt_client_connect_timeout(path, RT_CLIENT_TIMEOUT_MS, err);
}

rt_client_t *rt_client_connect_tcp_timeout(const char *host, int port,
                                           int timeout_ms, rt_error_t *err) {
  char ports[16];
  snprintf(ports, sizeof(ports), "%d", port);
  struct addrinfo hints = {0}, *res = NULL;
  hints.ai_socktype = SOCK_STREAM;
  int r = getaddrinfo(host, ports, &hints, &res);
  if (r != 0) {
    rt_set_error(err, RT_EIO, "cannot resolve %s: %s", host, gai_strerror(r));
    return NULL;
  }
  int fd = -1;
  for (struct addrinfo *a = res; a; a = a->ai_next) {
    fd = socket(a->ai_family, a->ai_socktype | SOCK_CLOEXEC, a->ai_protocol);
    if (fd >= 0 &&
        connect_within(fd, a->ai_addr, a->ai_addrlen, timeout_ms) == 0)
      break;
    if (fd >= 0) {
      int saved = errno;
      close(fd);
      errno = saved;
    }
    fd = -1;
  }
  freeaddrinfo(res);
  if (fd < 0) {
    rt_set_error(err, RT_EIO,
                 "cannot connect to %s:%d: %s (is raytreed listening there?)",
                 host, port, strerror(errno));
    return NULL;
  }
  int one = 1;
  setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
  return client_new(fd, 0, timeout_ms, err);
}

rt_client_t *rt_client_connect_tcp(const char *host, int port,
                                   rt_error_t *err) {
  return rt_client_connect_tcp_timeout(host, port, RT_CLIENT_TIMEOUT_MS, err);
}

void rt_client_set_timeout(rt_client_t *c, int timeout_ms) {
  c->timeout_ms = timeout_ms;
}

int rt_client_fd(const rt_client_t *c) {
  return c->fd;
}

uint32_t rt_client_in_flight(const rt_client_t *c) {
  return c->in_flight;
}

void rt_client_close(rt_client_t *c) {
  if (c == NULL)
    return;
  close(c->fd);
  free(c->rays);
  free(c);
}

/* Sends one frame, with pass_fd (>= 0) on its bytes; a partial write
 * breaks the connection. */
static rt_code_t send_frame_fd(rt_client_t *c, unsigned type, const void *meta,
                               size_t meta_len, struct iovec *data, int n_data,
                               uint64_t data_len, int pass_fd, uint32_t *id,
                               rt_error_t *err) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, c->next_id,
                         (uint32_t)meta_len, data_len};
  rt_frame_header_write(hdr, &h);
  struct iovec iov[8];
  iov[0].iov_base = hdr;
  iov[0].iov_len = sizeof(hdr);
  iov[1].iov_base = (void *)meta;
  iov[1].iov_len = meta_len;
  for (int i = 0; i < n_data; i++)
    iov[2 + i] = data[i];
  rt_code_t rc = write_all(c, iov, 2 + n_data, pass_fd, err);
  if (rc != RT_EOK)
    return broke(c, rc, err);
  c->next_id++;
  if (c->next_id == 0) /* 0 is the daemon's "no request" id */
    c->next_id = 1;
  if (id)
    *id = h.request_id;
  return RT_EOK;
}

static rt_code_t send_frame(rt_client_t *c, unsigned type, const void *meta,
                            size_t meta_len, struct iovec *data, int n_data,
                            uint64_t data_len, uint32_t *id, rt_error_t *err) {
  return send_frame_fd(c, type, meta, meta_len, data, n_data, data_len, -1, id,
                       err);
}

/* Reads the header and meta (malloc'ed into *meta) of the answer to the
 * oldest request in flight, checking its request id. An Error frame is
 * turned into its code and message here. Every failure that leaves the
 * stream mid-frame breaks the connection. */
static rt_code_t recv_head(rt_client_t *c, rt_frame_header_t *h, uint8_t **meta,
                           rt_error_t *err) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  *meta = NULL;
  rt_code_t rc = read_all(c, hdr, sizeof(hdr), err);
  if (rc == RT_EOK)
    rc = rt_frame_header_read(hdr, h, err);
  if (rc != RT_EOK)
    return broke(c, rc, err);
  uint32_t want = c->expect_id;
  /* An Error with id 0 refuses the connection itself (too many
   * connections, a frame it could not read): the daemon closes after it. */
  int farewell = h->type == RT_MSG_ERROR && h->request_id == 0;
  if (h->request_id != want && !farewell) {
    rt_set_error(err, RT_EPROTOCOL,
                 "an answer to request %u came where the answer to request "
                 "%u was due: this is not a raytreed answer",
                 h->request_id, want);
    return broke(c, RT_EPROTOCOL, err);
  }
  if (h->meta_len > RT_MAX_META_BYTES) { /* the daemon's own limit */
    rt_set_error(err, RT_EPROTOCOL,
                 "an answer's meta of %u bytes is over 1 MiB: this is not a "
                 "raytreed answer",
                 h->meta_len);
    return broke(c, RT_EPROTOCOL, err);
  }
  if (h->type != RT_MSG_BUILD_RESPONSE && h->data_len > MAX_SMALL_DATA) {
    rt_set_error(err, RT_EPROTOCOL,
                 "a %s answer with %llu bytes of data: this is not a "
                 "raytreed answer",
                 rt_msg_type_name(h->type), (unsigned long long)h->data_len);
    return broke(c, RT_EPROTOCOL, err);
  }
  *meta = malloc((size_t)h->meta_len + 1);
  if (*meta == NULL) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    return broke(c, RT_EOUT_OF_MEMORY, err);
  }
  if ((rc = read_all(c, *meta, h->meta_len, err)) != RT_EOK) {
    free(*meta);
    *meta = NULL;
    return broke(c, rc, err);
  }
  if (h->type != RT_MSG_ERROR) {
    c->expect_id = want + 1 ? want + 1 : 1;
    return RT_EOK;
  }
  Raytree__Error *e = raytree__error__unpack(NULL, h->meta_len, *meta);
  free(*meta);
  *meta = NULL;
  if (e == NULL) {
    rt_set_error(err, RT_EPROTOCOL, "cannot decode an Error frame");
    return broke(c, RT_EPROTOCOL, err);
  }
  rt_code_t code = rt_code_from_name(e->code);
  if (code == RT_E_COUNT || code == RT_EOK)
    rt_set_error(err, RT_EPROTOCOL, "unknown error code %s: %s", e->code,
                 e->message);
  else if (e->message[0])
    rt_set_error(err, code, "%s", e->message);
  else /* a caller prints the message: never an empty one */
    rt_set_error(err, code, "raytreed answered %s without a message", e->code);
  raytree__error__free_unpacked(e, NULL);
  code = err ? err->code : RT_EPROTOCOL;
  if (farewell || code == RT_EPROTOCOL)
    return broke(c, code, err);
  if ((rc = skip(c, h->data_len, err)) != RT_EOK)
    return broke(c, rc, err);
  c->expect_id = want + 1 ? want + 1 : 1;
  return code;
}

/* opt, or the defaults in *def when it is NULL: NULL options are the
 * defaults in every call that takes options, as a missing options field
 * is on the wire. */
static const rt_options_t *or_default(const rt_options_t *opt,
                                      rt_options_t *def) {
  if (opt != NULL)
    return opt;
  rt_options_default(def);
  return def;
}

/* The wire form of opt. */
static void options_msg(const rt_options_t *opt, Raytree__Options *o) {
  raytree__options__init(o);
  o->has_leaf_size = o->has_max_depth = o->has_uv_bounds = o->has_invalid = 1;
  o->has_want_nodes = o->has_want_leaves = o->has_want_node_bounds = 1;
  o->leaf_size = opt->leaf_size;
  o->max_depth = opt->max_depth;
  o->uv_bounds = opt->uv_bounds == RT_UV_FULL ? RAYTREE__UV_BOUNDS__UV_FULL
                                              : RAYTREE__UV_BOUNDS__UV_TIGHT;
  o->invalid = opt->invalid == RT_INVALID_SEPARATE
                   ? RAYTREE__INVALID_POLICY__INVALID_SEPARATE
                   : RAYTREE__INVALID_POLICY__INVALID_REJECT;
  o->want_nodes = (opt->want & RT_WANT_NODES) != 0;
  o->want_leaves = (opt->want & RT_WANT_LEAVES) != 0;
  o->want_node_bounds = (opt->want & RT_WANT_NODE_BOUNDS) != 0;
  /* Sent only when it is not the default, so a default request's bytes
   * are what they always were. */
  o->has_leaf_order = opt->leaf_order != RT_LEAF_ORDER_KEY;
  o->leaf_order = opt->leaf_order == RT_LEAF_ORDER_INDEX
                      ? RAYTREE__LEAF_ORDER__LEAF_ORDER_INDEX
                      : RAYTREE__LEAF_ORDER__LEAF_ORDER_KEY;
}

/* Room for one more build in the ring of those in flight. */
static rt_code_t ring_room(rt_client_t *c, rt_error_t *err) {
  if (c->in_flight < c->rays_cap)
    return RT_EOK;
  uint32_t cap = c->rays_cap ? 2 * c->rays_cap : 16; /* oldest first */
  sent_t *ring = malloc(cap * sizeof(*ring));
  if (ring == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
  for (uint32_t i = 0; i < c->in_flight; i++)
    ring[i] = c->rays[(c->rays_head + i) % c->rays_cap];
  free(c->rays);
  c->rays = ring;
  c->rays_cap = cap;
  c->rays_head = 0;
  return RT_EOK;
}

static void ring_push(rt_client_t *c, sent_t sent) {
  c->rays[(c->rays_head + c->in_flight++) % c->rays_cap] = sent;
}

/* rt_client_send_build within the call begun already. */
static rt_code_t send_build(rt_client_t *c, const rt_batch_t *batch,
                            const rt_options_t *opt, uint32_t *request_id,
                            rt_error_t *err) {
  rt_options_t def;
  opt = or_default(opt, &def);
  if (batch == NULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT, "no batch given");
  if (batch->n > UINT32_MAX)
    return rt_set_error(err, RT_ETOO_LARGE,
                        "%zu rays in one request: send at most 2^32 - 1",
                        batch->n);
  if (batch->n > 0 && (batch->origins == NULL || batch->directions == NULL))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "a batch of %zu rays needs origins and directions",
                        batch->n);
  /* Checked here, not only by the daemon: a value out of range would go
   * out as some other option (options_msg knows only the valid ones). */
  rt_code_t rc = rt_options_check(opt, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Options o;
  options_msg(opt, &o);
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = (uint32_t)batch->n;
  req.options = &o;
  uint8_t meta[128];
  size_t meta_len = raytree__build_request__pack(&req, meta);
  rc = ring_room(c, err);
  if (rc != RT_EOK)
    return rc;
  struct iovec data[2] = {{(void *)batch->origins, 12 * batch->n},
                          {(void *)batch->directions, 12 * batch->n}};
  rc = send_frame(c, RT_MSG_BUILD_REQUEST, meta, meta_len, data, 2,
                  24 * (uint64_t)batch->n, request_id, err);
  if (rc == RT_EOK)
    ring_push(c, (sent_t){(uint32_t)batch->n, NULL, 0, 0,
                          opt->leaf_order == RT_LEAF_ORDER_INDEX, opt->want,
                          opt->invalid == RT_INVALID_SEPARATE});
  return rc;
}

/* rt_client_send_build_shm within the call begun already. */
static rt_code_t send_build_shm(rt_client_t *c, rt_region_t *r,
                                const rt_shm_batch_t *b,
                                const rt_options_t *opt, uint32_t *request_id,
                                rt_error_t *err) {
  rt_options_t def;
  opt = or_default(opt, &def);
  if (r == NULL || b == NULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        r ? "no rt_shm_batch_t given (rt_shm_layout fills one)"
                          : "no region given");
  if (b->n > UINT32_MAX)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "%zu rays in one request: send at most 2^32 - 1", b->n);
  rt_code_t rc = rt_options_check(opt, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Options o;
  options_msg(opt, &o);
  Raytree__ShmBuildRequest req = RAYTREE__SHM_BUILD_REQUEST__INIT;
  req.region = r->id;
  req.n_rays = (uint32_t)b->n;
  req.origins_offset = b->origins_offset;
  req.directions_offset = b->directions_offset;
  req.out_offset = b->out_offset;
  req.out_size = b->out_size;
  req.options = &o;
  uint8_t meta[192];
  size_t meta_len = raytree__shm_build_request__pack(&req, meta);
  rc = ring_room(c, err);
  if (rc != RT_EOK)
    return rc;
  rc = send_frame(c, RT_MSG_BUILD_SHM_REQUEST, meta, meta_len, NULL, 0, 0,
                  request_id, err);
  if (rc == RT_EOK)
    ring_push(c, (sent_t){(uint32_t)b->n, r, b->out_offset, b->out_size,
                          opt->leaf_order == RT_LEAF_ORDER_INDEX, opt->want,
                          opt->invalid == RT_INVALID_SEPARATE});
  return rc;
}

/* Where each array of a BuildResponse goes in the tree, its element size
 * and the element count its tree's counts call for. */
static void **tree_slot(rt_tree_t *t, const char *name, unsigned *elem,
                        uint64_t *expect) {
#define XX(field, type, dtype, n, per, want)                                   \
  if (!strcmp(name, #field)) {                                                 \
    *elem = sizeof(type);                                                      \
    *expect = (uint64_t)(per)*t->n;                                            \
    return (void **)&t->field;                                                 \
  }
  RT_TREE_ARRAY_MAP(XX)
#undef XX
  return NULL;
}

static int by_offset(const void *a, const void *b) {
  const Raytree__Array *x = *(Raytree__Array *const *)a,
                       *y = *(Raytree__Array *const *)b;
  return x->offset < y->offset ? -1 : x->offset > y->offset;
}

/* Reads the data section of a BuildResponse r into out, in offset order,
 * each array straight into its own allocation. Never trusts the sizes:
 * each array must fit the data section and hold exactly what the counts
 * say, or the caller would read past it. */
static rt_code_t read_arrays(rt_client_t *c, Raytree__BuildResponse *r,
                             uint64_t data_len, rt_tree_t *out,
                             rt_error_t *err) {
  if (r->n_arrays > 1) /* an empty tree may have none (and a NULL list) */
    qsort(r->arrays, r->n_arrays, sizeof(*r->arrays), by_offset);
  uint64_t at = 0;
  for (size_t i = 0; i < r->n_arrays; i++) {
    Raytree__Array *a = r->arrays[i];
    unsigned elem = 1;
    uint64_t expect = UINT64_MAX;
    void **slot = tree_slot(out, a->name, &elem, &expect);
    if (slot != NULL && a->count != expect)
      return rt_set_error(
          err, RT_EPROTOCOL, "array %s holds %llu elements, expected %llu",
          a->name, (unsigned long long)a->count, (unsigned long long)expect);
    if (a->count > data_len / elem || a->offset < at || a->offset > data_len ||
        a->count * elem > data_len - a->offset)
      return rt_set_error(err, RT_EPROTOCOL, "array %s lies outside the data",
                          a->name);
    uint64_t bytes = a->count * elem;
    rt_code_t rc = skip(c, a->offset - at, err);
    if (rc != RT_EOK)
      return rc;
    at = a->offset;
    if (slot == NULL || *slot != NULL) /* unknown, or twice: drop */
      continue;
    if ((*slot = malloc(bytes ? bytes : 1)) == NULL)
      return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    if ((rc = read_all(c, *slot, bytes, err)) != RT_EOK)
      return rc;
    at += bytes;
  }
  /* The permutation always comes: a tree without it is not a tree. */
  if (out->perm == NULL && out->n_valid > 0)
    return rt_set_error(err, RT_EPROTOCOL, "the answer lacks array perm");
  if (data_len - at > MAX_TRAILING_DATA)
    return rt_set_error(err, RT_EPROTOCOL,
                        "%llu bytes of data after the last array: this is "
                        "not a raytreed answer",
                        (unsigned long long)(data_len - at));
  return skip(c, data_len - at, err);
}

/* Points out's arrays into the region of a shared-memory answer r. Never
 * trusts the offsets: each array must lie in the output area the request
 * gave, aligned to its elements, and hold what the counts say. */
static rt_code_t view_arrays(const sent_t *sent, Raytree__BuildResponse *r,
                             uint64_t data_len, rt_tree_t *out,
                             rt_error_t *err) {
  out->view = 1; /* rt_tree_free then frees nothing of the region */
  if (data_len != 0 || !r->has_region || r->region != sent->region->id)
    return rt_set_error(err, RT_EPROTOCOL,
                        "a shared-memory answer with a data section or for "
                        "another region: this is not a raytreed answer");
  uint64_t lo = sent->out_offset, hi = sent->out_offset + sent->out_size;
  if (hi < lo || hi > sent->region->size)
    return rt_set_error(err, RT_EPROTOCOL,
                        "the output area lies outside the region");
  for (size_t i = 0; i < r->n_arrays; i++) {
    Raytree__Array *a = r->arrays[i];
    unsigned elem = 1;
    uint64_t expect = UINT64_MAX;
    void **slot = tree_slot(out, a->name, &elem, &expect);
    if (slot == NULL || *slot != NULL) /* unknown, or twice: skip */
      continue;
    if (a->count != expect)
      return rt_set_error(
          err, RT_EPROTOCOL, "array %s holds %llu elements, expected %llu",
          a->name, (unsigned long long)a->count, (unsigned long long)expect);
    if (a->offset < lo || a->offset > hi || a->offset % elem != 0 ||
        a->count > (hi - a->offset) / elem)
      return rt_set_error(err, RT_EPROTOCOL,
                          "array %s lies outside the output area", a->name);
    *slot = sent->region->base + a->offset;
  }
  if (out->perm == NULL && out->n_valid > 0)
    return rt_set_error(err, RT_EPROTOCOL, "the answer lacks array perm");
  return RT_EOK;
}

/* RT_EOK if the rays of each of t's leaves ascend by index (or t has no
 * nodes or no leaves to tell), in O(n): a daemon that predates leaf_order
 * ignores the option and answers in key order. */
static rt_code_t check_index_order(const rt_tree_t *t, rt_error_t *err) {
  if (t->leaves == NULL || t->first == NULL || t->count == NULL)
    return RT_EOK;
  uint64_t total = 0;
  for (uint32_t l = 0; l < t->n_leaves; l++) {
    uint32_t node = t->leaves[l];
    if (node >= t->n_nodes)
      return rt_set_error(err, RT_EPROTOCOL, "leaf %u names node %u of %u", l,
                          node, t->n_nodes);
    uint64_t first = t->first[node], count = t->count[node];
    total += count; /* leaves are disjoint: bounds the work by n_valid */
    if (first + count > t->n_valid || total > t->n_valid)
      return rt_set_error(err, RT_EPROTOCOL,
                          "the rays of leaf %u lie outside perm", l);
    for (uint64_t i = first + 1; i < first + count; i++)
      if (t->perm[i] <= t->perm[i - 1])
        return rt_set_error(err, RT_EPROTOCOL,
                            "leaf_order = index was asked for but the rays "
                            "of leaf %u came in key order: this daemon does "
                            "not know leaf_order (see the options of "
                            "rt_client_info); ask for key order or upgrade "
                            "raytreed",
                            l);
  }
  return RT_EOK;
}

/* RT_EOK if t is a tree (rt_tree_check) holding what the request asked
 * for, so that a caller may walk whatever it asked for without checking:
 * a hostile or broken daemon's answer is refused, never returned. */
static rt_code_t check_answer(const sent_t *sent, const rt_tree_t *t,
                              rt_error_t *err) {
  rt_code_t rc = rt_tree_check(t, err);
  if (rc != RT_EOK)
    return rc;
  const char *lacks = NULL;
  if ((sent->want & RT_WANT_NODES) && t->first == NULL)
    lacks = "nodes";
  else if ((sent->want & RT_WANT_LEAVES) && t->n_valid && !t->leaves)
    lacks = "leaves";
  else if ((sent->want & RT_WANT_NODE_BOUNDS) && !t->node_bounds)
    lacks = "node_bounds";
  if (lacks)
    return rt_set_error(err, RT_EPROTOCOL,
                        "%s were asked for and the answer has none: this is "
                        "not a raytreed answer",
                        lacks);
  if (!sent->separate && t->n_invalid)
    return rt_set_error(err, RT_EPROTOCOL,
                        "%u invalid rays listed under invalid = reject: this "
                        "is not a raytreed answer",
                        t->n_invalid);
  return sent->index_order ? check_index_order(t, err) : RT_EOK;
}

rt_code_t rt_client_send_build(rt_client_t *c, const rt_batch_t *batch,
                               const rt_options_t *opt, uint32_t *request_id,
                               rt_error_t *err) {
  rt_code_t rc = begin(c, err);
  return rc != RT_EOK ? rc : send_build(c, batch, opt, request_id, err);
}

/* The meta of the answer to `sent`, checked to be a BuildResponse of the
 * type it may have: a shared-memory build's answer is a
 * BUILD_SHM_RESPONSE, or an inline BUILD_RESPONSE when the tree did not
 * fit its output area (docs/PROTOCOL.md section 12.3). NULL after breaking
 * the connection. */
static Raytree__BuildResponse *answer_meta(rt_client_t *c, const sent_t *sent,
                                           const rt_frame_header_t *h,
                                           uint8_t *meta, rt_error_t *err) {
  unsigned want_type =
      sent->region ? RT_MSG_BUILD_SHM_RESPONSE : RT_MSG_BUILD_RESPONSE;
  Raytree__BuildResponse *r = NULL;
  if ((h->type == want_type || h->type == RT_MSG_BUILD_RESPONSE) &&
      (r = raytree__build_response__unpack(NULL, h->meta_len, meta)) != NULL &&
      r->n_root_bounds == RT_ROOTS * 2 * RT_DIMS && r->n_rays == sent->n_rays &&
      r->n_valid <= r->n_rays) {
    free(meta);
    return r;
  }
  free(meta);
  if (r && r->n_root_bounds == RT_ROOTS * 2 * RT_DIMS)
    rt_set_error(err, RT_EPROTOCOL,
                 "an answer for %u rays (%u valid) to a request of %u rays: "
                 "this is not the answer to that request",
                 r->n_rays, r->n_valid, sent->n_rays);
  else
    rt_set_error(err, RT_EPROTOCOL, "expected a %s, got frame type %u (%s)",
                 rt_msg_type_name(want_type), h->type,
                 rt_msg_type_name(h->type));
  if (r)
    raytree__build_response__free_unpacked(r, NULL);
  broke(c, RT_EPROTOCOL, err);
  return NULL;
}

/* The counts, root bounds and timings of r into out. */
static void answer_head(const Raytree__BuildResponse *r, rt_tree_t *out) {
  out->n_rays = r->n_rays;
  out->n_valid = r->n_valid;
  out->n_nodes = r->n_nodes;
  out->n_leaves = r->n_leaves;
  out->n_invalid = r->n_invalid;
  out->depth = r->depth;
  memcpy(out->root_bounds, r->root_bounds, sizeof(out->root_bounds));
  for (size_t i = 0; i < r->n_timings; i++) {
#define XX(name)                                                               \
  if (!strcmp(r->timings[i]->phase, #name))                                    \
    out->timings.name = r->timings[i]->seconds;
    RT_PHASE_MAP(XX)
#undef XX
  }
}

/* rt_client_recv_build within the call begun already. */
static rt_code_t recv_build(rt_client_t *c, uint32_t *request_id,
                            rt_tree_t *out, rt_error_t *err) {
  if (rt_client_in_flight(c) == 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "no build request is in flight: call "
                        "rt_client_send_build first");
  rt_frame_header_t h = {0};
  uint8_t *meta = NULL;
  /* Whatever comes answers the oldest build: it leaves the ring. */
  sent_t sent = c->rays[c->rays_head];
  c->rays_head = (c->rays_head + 1) % c->rays_cap;
  c->in_flight--;
  rt_code_t rc = recv_head(c, &h, &meta, err);
  if (request_id)
    *request_id = h.request_id;
  if (rc != RT_EOK)
    return rc;
  Raytree__BuildResponse *r = answer_meta(c, &sent, &h, meta, err);
  if (r == NULL)
    return RT_EPROTOCOL;
  answer_head(r, out);
  int in_region = h.type == RT_MSG_BUILD_SHM_RESPONSE;
  rc = in_region ? view_arrays(&sent, r, h.data_len, out, err)
                 : read_arrays(c, r, h.data_len, out, err);
  raytree__build_response__free_unpacked(r, NULL);
  if (rc == RT_EOK)
    rc = check_answer(&sent, out, err);
  if (rc != RT_EOK) {
    if (in_region)
      memset(out, 0, sizeof(*out)); /* a view: nothing to free */
    else
      rt_tree_free(out);
    return broke(c, rc, err);
  }
  return RT_EOK;
}

rt_code_t rt_client_recv_build(rt_client_t *c, uint32_t *request_id,
                               rt_tree_t *out, rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  rt_code_t rc = begin(c, err);
  return rc != RT_EOK ? rc : recv_build(c, request_id, out, err);
}

/* One call, one deadline: the send and the answer together. */
rt_code_t rt_client_build(rt_client_t *c, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  rt_code_t rc = begin(c, err);
  if (rc == RT_EOK && rt_client_in_flight(c) > 0)
    rc = rt_set_error(err, RT_EINVALID_ARGUMENT,
                      "%u builds are in flight: receive their answers first",
                      rt_client_in_flight(c));
  if (rc == RT_EOK)
    rc = send_build(c, batch, opt, NULL, err);
  return rc != RT_EOK ? rc : recv_build(c, NULL, out, err);
}

/* Sends a request of `type` with `meta` and reads the head of its answer,
 * which must be of type `answer`; its data is skipped. *got is malloc'ed
 * (free it) and *got_len its length. */
static rt_code_t round_trip(rt_client_t *c, unsigned type, const void *meta,
                            size_t meta_len, unsigned answer, uint8_t **got,
                            uint32_t *got_len, rt_error_t *err) {
  *got = NULL;
  rt_code_t rc = begin(c, err);
  if (rc != RT_EOK)
    return rc;
  if (rt_client_in_flight(c) > 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "%u builds are in flight: receive their answers "
                        "first",
                        rt_client_in_flight(c));
  rt_frame_header_t h = {0};
  if ((rc = send_frame(c, type, meta, meta_len, NULL, 0, 0, NULL, err)) !=
          RT_EOK ||
      (rc = recv_head(c, &h, got, err)) != RT_EOK)
    return rc;
  if (h.type != answer) {
    free(*got);
    *got = NULL;
    rt_set_error(err, RT_EPROTOCOL, "expected %s, got %s",
                 rt_msg_type_name(answer), rt_msg_type_name(h.type));
    return broke(c, RT_EPROTOCOL, err);
  }
  if ((rc = skip(c, h.data_len, err)) != RT_EOK) {
    free(*got);
    *got = NULL;
    return broke(c, rc, err);
  }
  *got_len = h.meta_len;
  return RT_EOK;
}

rt_code_t rt_client_ping(rt_client_t *c, rt_error_t *err) {
  uint8_t *meta;
  uint32_t len;
  rt_code_t rc =
      round_trip(c, RT_MSG_PING, NULL, 0, RT_MSG_PONG, &meta, &len, err);
  free(meta);
  return rc;
}

/* Sends an empty request of `type` and unpacks the answer's meta with
 * `desc` (a message of proto/raytree.proto): *msg is the caller's to free
 * with protobuf_c_message_free_unpacked. */
static rt_code_t ask(rt_client_t *c, unsigned type, unsigned answer,
                     const ProtobufCMessageDescriptor *desc,
                     ProtobufCMessage **msg, rt_error_t *err) {
  uint8_t *meta;
  uint32_t len = 0;
  *msg = NULL;
  rt_code_t rc = round_trip(c, type, NULL, 0, answer, &meta, &len, err);
  if (rc != RT_EOK)
    return rc;
  *msg = protobuf_c_message_unpack(desc, NULL, len, meta);
  free(meta);
  if (*msg == NULL)
    return rt_set_error(err, RT_EPROTOCOL, "cannot decode %s", desc->name);
  return RT_EOK;
}

rt_code_t rt_client_stat(rt_client_t *c, const char *name, uint64_t *value,
                         rt_error_t *err) {
  ProtobufCMessage *msg;
  rt_code_t rc = ask(c, RT_MSG_STATS_REQUEST, RT_MSG_STATS,
                     &raytree__stats__descriptor, &msg, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Stats *s = (Raytree__Stats *)msg;
  rc = rt_set_error(err, RT_EINVALID_ARGUMENT,
                    "raytreed has no counter named "
                    "%s",
                    name);
  for (size_t i = 0; i < s->n_counters; i++)
    if (!strcmp(s->counters[i]->name, name)) {
      *value = s->counters[i]->value;
      rc = RT_EOK;
      rt_clear_error(err);
    }
  protobuf_c_message_free_unpacked(msg, NULL);
  return rc;
}

rt_code_t rt_client_info(rt_client_t *c, rt_info_t *info, rt_error_t *err) {
  memset(info, 0, sizeof(*info));
  ProtobufCMessage *msg;
  rt_code_t rc = ask(c, RT_MSG_INFO_REQUEST, RT_MSG_INFO,
                     &raytree__info__descriptor, &msg, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Info *m = (Raytree__Info *)msg;
  snprintf(info->version, sizeof(info->version), "%s", m->version);
  info->protocol_version = m->protocol_version;
  snprintf(info->device_name, sizeof(info->device_name), "%s", m->device_name);
  snprintf(info->device_type, sizeof(info->device_type), "%s", m->device_type);
  for (size_t i = 0; i < m->n_limits; i++) {
#define XX(limit)                                                              \
  if (!strcmp(m->limits[i]->name, #limit))                                     \
    info->limit = m->limits[i]->value;
    RT_INFO_LIMIT_MAP(XX)
#undef XX
  }
  protobuf_c_message_free_unpacked(msg, NULL);
  return RT_EOK;
}

rt_code_t rt_client_device(rt_client_t *c, char *buf, size_t len,
                           rt_error_t *err) {
  rt_info_t info;
  rt_code_t rc = rt_client_info(c, &info, err);
  if (rc == RT_EOK)
    snprintf(buf, len, "%s", info.device_name);
  return rc;
}

rt_code_t rt_client_send_build_shm(rt_client_t *c, rt_region_t *r,
                                   const rt_shm_batch_t *b,
                                   const rt_options_t *opt,
                                   uint32_t *request_id, rt_error_t *err) {
  rt_code_t rc = begin(c, err);
  return rc != RT_EOK ? rc : send_build_shm(c, r, b, opt, request_id, err);
}

rt_code_t rt_client_build_shm(rt_client_t *c, rt_region_t *r,
                              const rt_shm_batch_t *b, const rt_options_t *opt,
                              rt_tree_t *out, rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  rt_code_t rc = begin(c, err);
  if (rc == RT_EOK && rt_client_in_flight(c) > 0)
    rc = rt_set_error(err, RT_EINVALID_ARGUMENT,
                      "%u builds are in flight: receive their answers first",
                      rt_client_in_flight(c));
  if (rc == RT_EOK)
    rc = send_build_shm(c, r, b, opt, NULL, err);
  return rc != RT_EOK ? rc : recv_build(c, NULL, out, err);
}

/* An upper bound of the answer's bytes, array by array as the daemon lays
 * them out (proto/codec.c place_arrays: each padded to RT_FRAME_ALIGN). */
uint64_t rt_shm_out_bytes(size_t n, const rt_options_t *opt) {
  rt_options_t def;
  opt = or_default(opt, &def);
  const uint64_t rays = n, want = opt->want;
  const uint64_t nodes = rt_tree_max_nodes(rays, opt);
  /* perm and invalid share the rays, each padded by at most 4 bytes. */
  uint64_t bytes = 4 * rays + 8;
  if (want & RT_WANT_NODES) /* first, count, child_first; child_count,
                               level; cell */
    bytes +=
        3 * rt_frame_align(4 * nodes) + 2 * rt_frame_align(nodes) + 8 * nodes;
  if (want & RT_WANT_LEAVES) /* non-empty leaves: at most one a ray */
    bytes += rt_frame_align(4 * (rays < nodes ? rays : nodes));
  if (want & RT_WANT_NODE_BOUNDS)
    bytes += 4 * 2 * RT_DIMS * nodes;
  return rt_frame_align(bytes);
}

/* x rounded up to a multiple of 64: a CPU device reads rays best so. */
static uint64_t align64(uint64_t x) {
  return (x + 63) / 64 * 64;
}

uint64_t rt_shm_layout(size_t n, const rt_options_t *opt, uint64_t at,
                       rt_shm_batch_t *b) {
  const uint64_t o = align64(at), d = align64(o + 12 * (uint64_t)n);
  const uint64_t out = align64(d + 12 * (uint64_t)n);
  *b = (rt_shm_batch_t){.n = n,
                        .origins_offset = o,
                        .directions_offset = d,
                        .out_offset = out,
                        .out_size = rt_shm_out_bytes(n, opt)};
  return out + b->out_size;
}

rt_region_t *rt_client_region_for_rays(rt_client_t *c, size_t n,
                                       const rt_options_t *opt,
                                       rt_shm_batch_t *b, rt_error_t *err) {
  uint64_t bytes = rt_shm_layout(n, opt, 0, b);
  if (bytes > SIZE_MAX) {
    rt_set_error(err, RT_ETOO_LARGE,
                 "a region for %zu rays takes %llu bytes: send fewer rays", n,
                 (unsigned long long)bytes);
    return NULL;
  }
  return rt_client_region_new(c, (size_t)bytes, err);
}

/* Where b puts `which` of its rays in r, when all n x 3 floats lie in r. */
static float *shm_rays(const rt_region_t *r, const rt_shm_batch_t *b,
                       uint64_t offset) {
  if (r == NULL || b == NULL || offset % 4 != 0 || offset > r->size ||
      12 * (uint64_t)b->n > r->size - offset)
    return NULL;
  return (float *)(r->base + offset);
}

float *rt_shm_origins(const rt_region_t *r, const rt_shm_batch_t *b) {
  return shm_rays(r, b, b ? b->origins_offset : 0);
}

float *rt_shm_directions(const rt_region_t *r, const rt_shm_batch_t *b) {
  return shm_rays(r, b, b ? b->directions_offset : 0);
}

void *rt_region_data(const rt_region_t *r) {
  return r->base;
}

size_t rt_region_size(const rt_region_t *r) {
  return r->size;
}

/* A memfd of `bytes`, sealed so that it can neither shrink nor grow, and
 * mapped: -1 with err, or its descriptor. */
static int region_create(rt_region_t *g, size_t bytes, rt_error_t *err) {
  int fd = memfd_create("raytree-region", MFD_CLOEXEC | MFD_ALLOW_SEALING);
  if (fd < 0 || ftruncate(fd, (off_t)bytes) < 0 ||
      fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK | F_SEAL_GROW) < 0) {
    rt_set_error(err, RT_EIO, "cannot create a memfd of %zu bytes: %s", bytes,
                 strerror(errno));
    if (fd >= 0)
      close(fd);
    return -1;
  }
  void *base = mmap(NULL, bytes, PROT_READ | PROT_WRITE,
                    MAP_SHARED | MAP_POPULATE, fd, 0);
  if (base == MAP_FAILED) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "cannot map a region of %zu bytes: %s",
                 bytes, strerror(errno));
    close(fd);
    return -1;
  }
  g->base = base;
  g->size = bytes;
  return fd;
}

/* Sends the registration of fd and reads its Region answer. */
static rt_code_t region_register(rt_client_t *c, rt_region_t *g, int fd,
                                 rt_error_t *err) {
  Raytree__RegisterRegion reg = RAYTREE__REGISTER_REGION__INIT;
  reg.has_size = 1;
  reg.size = g->size;
  uint8_t meta[32];
  size_t meta_len = raytree__register_region__pack(&reg, meta);
  rt_frame_header_t h = {0};
  uint8_t *got = NULL;
  rt_code_t rc = send_frame_fd(c, RT_MSG_REGISTER_REGION, meta, meta_len, NULL,
                               0, 0, fd, NULL, err);
  if (rc == RT_EOK)
    rc = recv_head(c, &h, &got, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Region *m = h.type == RT_MSG_REGION && h.data_len == 0
                           ? raytree__region__unpack(NULL, h.meta_len, got)
                           : NULL;
  free(got);
  if (m == NULL || m->size != g->size) {
    if (m)
      raytree__region__free_unpacked(m, NULL);
    rt_set_error(err, RT_EPROTOCOL, "expected a Region answer, got %s",
                 rt_msg_type_name(h.type));
    return broke(c, RT_EPROTOCOL, err);
  }
  g->id = m->region;
  raytree__region__free_unpacked(m, NULL);
  return RT_EOK;
}

rt_region_t *rt_client_region_new(rt_client_t *c, size_t bytes,
                                  rt_error_t *err) {
  if (begin(c, err) != RT_EOK)
    return NULL;
  if (!c->is_unix || bytes == 0 || rt_client_in_flight(c) > 0) {
    rt_set_error(err, RT_EINVALID_ARGUMENT,
                 !c->is_unix  ? "shared-memory regions need a Unix socket "
                                "connection (rt_client_connect)"
                 : bytes == 0 ? "a region of 0 bytes"
                              : "builds are in flight: receive their answers "
                                "first");
    return NULL;
  }
  rt_region_t *g = calloc(1, sizeof(*g));
  if (g == NULL) {
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    return NULL;
  }
  int fd = region_create(g, bytes, err);
  rt_code_t rc = fd < 0 ? RT_EIO : region_register(c, g, fd, err);
  if (fd >= 0)
    close(fd); /* the mappings keep the memory, here and in the daemon */
  if (rc != RT_EOK) {
    if (g->base)
      munmap(g->base, g->size);
    free(g);
    return NULL;
  }
  return g;
}

rt_code_t rt_client_region_free(rt_client_t *c, rt_region_t *r,
                                rt_error_t *err) {
  rt_clear_error(err);
  if (r == NULL)
    return RT_EOK;
  rt_code_t rc = RT_EOK;
  if (c != NULL) {
    Raytree__UnregisterRegion m = RAYTREE__UNREGISTER_REGION__INIT;
    m.region = r->id;
    uint8_t meta[16], *got = NULL;
    uint32_t len = 0;
    size_t meta_len = raytree__unregister_region__pack(&m, meta);
    rc = round_trip(c, RT_MSG_UNREGISTER_REGION, meta, meta_len, RT_MSG_REGION,
                    &got, &len, err);
    free(got);
  }
  munmap(r->base, r->size);
  free(r);
  return rc;
}
