#include "raytree/client.h"

#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "codec.h"
#include "frame.h"
#include "raytree.pb-c.h"

/* Padding a daemon may put after the last array of a data section: more
 * is not a raytreed answer, and a client must not wait to skip it. */
#define MAX_TRAILING_DATA 4096
/* The data an Info, Stats, Pong or Error answer may carry (none today). */
#define MAX_SMALL_DATA (1u << 20)

struct rt_client {
  int fd;             /* the connection */
  uint32_t next_id;   /* id of the next request sent, counted up */
  uint32_t expect_id; /* id of the oldest request not yet answered */
  uint32_t in_flight; /* builds sent whose answers have not been read */
  uint32_t *rays;     /* ring of their ray counts, oldest at rays_head */
  uint32_t rays_cap, rays_head;
  int timeout_ms;     /* of each call; <= 0 waits for ever */
  double deadline;    /* of the call in progress, monotonic seconds */
  char broken[600];   /* why the connection is unusable; "" while usable */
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
                            "%s: no progress within the timeout of %d ms "
                            "(rt_client_set_timeout, --timeout)",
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

static rt_code_t write_all(rt_client_t *c, struct iovec *iov, int n,
                           rt_error_t *err) {
  while (n > 0) {
    /* MSG_NOSIGNAL: a daemon that hung up is an error code for the caller,
     * never a SIGPIPE that kills the renderer. MSG_DONTWAIT: poll bounds
     * every wait. */
    struct msghdr m = {0};
    m.msg_iov = iov;
    m.msg_iovlen = (size_t)(n > IOV_MAX ? IOV_MAX : n);
    ssize_t w = sendmsg(c->fd, &m, MSG_NOSIGNAL | MSG_DONTWAIT);
    if (w < 0) {
      if (errno == EINTR)
        continue;
      rt_code_t rc;
      if (errno == EAGAIN || errno == EWOULDBLOCK)
        rc = wait_fd(c, POLLOUT, "sending to raytreed", err);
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
    do
      r = poll(&p, 1, timeout_ms > 0 ? timeout_ms : -1);
    while (r < 0 && errno == EINTR);
    int soerr = 0;
    socklen_t sl = sizeof(soerr);
    if (r == 0) {
      errno = ETIMEDOUT;
      r = -1;
    } else if (r > 0 && getsockopt(fd, SOL_SOCKET, SO_ERROR, &soerr, &sl) == 0) {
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
static rt_client_t *client_new(int fd, int timeout_ms, rt_error_t *err) {
  rt_client_t *c = calloc(1, sizeof(*c));
  if (c == NULL) {
    close(fd);
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    return NULL;
  }
  c->fd = fd;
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
  return client_new(fd, timeout_ms, err);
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
    if (fd >= 0 && connect_within(fd, a->ai_addr, a->ai_addrlen,
                                  timeout_ms) == 0)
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
  return client_new(fd, timeout_ms, err);
}

rt_client_t *rt_client_connect_tcp(const char *host, int port,
                                   rt_error_t *err) {
  return rt_client_connect_tcp_timeout(host, port, RT_CLIENT_TIMEOUT_MS, err);
}

void rt_client_set_timeout(rt_client_t *c, int timeout_ms) {
  c->timeout_ms = timeout_ms;
}

int rt_client_fd(const rt_client_t *c) { return c->fd; }

uint32_t rt_client_in_flight(const rt_client_t *c) { return c->in_flight; }

void rt_client_close(rt_client_t *c) {
  if (c == NULL)
    return;
  close(c->fd);
  free(c->rays);
  free(c);
}

/* Sends one frame; a partial write breaks the connection. */
static rt_code_t send_frame(rt_client_t *c, unsigned type, const void *meta,
                            size_t meta_len, struct iovec *data, int n_data,
                            uint64_t data_len, uint32_t *id, rt_error_t *err) {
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
  rt_code_t rc = write_all(c, iov, 2 + n_data, err);
  if (rc != RT_EOK)
    return broke(c, rc, err);
  c->next_id++;
  if (c->next_id == 0) /* 0 is the daemon's "no request" id */
    c->next_id = 1;
  if (id)
    *id = h.request_id;
  return RT_EOK;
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
  else
    rt_set_error(err, code, "%s", e->message);
  raytree__error__free_unpacked(e, NULL);
  code = err ? err->code : RT_EPROTOCOL;
  if (farewell || code == RT_EPROTOCOL)
    return broke(c, code, err);
  if ((rc = skip(c, h->data_len, err)) != RT_EOK)
    return broke(c, rc, err);
  c->expect_id = want + 1 ? want + 1 : 1;
  return code;
}

/* rt_client_send_build within the call begun already. */
static rt_code_t send_build(rt_client_t *c, const rt_batch_t *batch,
                            const rt_options_t *opt, uint32_t *request_id,
                            rt_error_t *err) {
  if (batch->n > UINT32_MAX)
    return rt_set_error(err, RT_ETOO_LARGE,
                        "%zu rays in one request: send at most 2^32 - 1",
                        batch->n);
  if (batch->n > 0 && (batch->origins == NULL || batch->directions == NULL))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "a batch of %zu rays needs origins and directions",
                        batch->n);
  Raytree__Options o = RAYTREE__OPTIONS__INIT;
  o.has_leaf_size = o.has_max_depth = o.has_uv_bounds = o.has_invalid = 1;
  o.has_want_nodes = o.has_want_leaves = o.has_want_node_bounds = 1;
  o.leaf_size = opt->leaf_size;
  o.max_depth = opt->max_depth;
  o.uv_bounds = opt->uv_bounds == RT_UV_FULL ? RAYTREE__UV_BOUNDS__UV_FULL
                                             : RAYTREE__UV_BOUNDS__UV_TIGHT;
  o.invalid = opt->invalid == RT_INVALID_SEPARATE
                  ? RAYTREE__INVALID_POLICY__INVALID_SEPARATE
                  : RAYTREE__INVALID_POLICY__INVALID_REJECT;
  o.want_nodes = (opt->want & RT_WANT_NODES) != 0;
  o.want_leaves = (opt->want & RT_WANT_LEAVES) != 0;
  o.want_node_bounds = (opt->want & RT_WANT_NODE_BOUNDS) != 0;
  /* Sent only when it is not the default, so a default request's bytes
   * are what they always were. */
  o.has_leaf_order = opt->leaf_order != RT_LEAF_ORDER_KEY;
  o.leaf_order = opt->leaf_order == RT_LEAF_ORDER_INDEX
                     ? RAYTREE__LEAF_ORDER__LEAF_ORDER_INDEX
                     : RAYTREE__LEAF_ORDER__LEAF_ORDER_KEY;
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = (uint32_t)batch->n;
  req.options = &o;
  uint8_t meta[128];
  size_t meta_len = raytree__build_request__pack(&req, meta);
  if (c->in_flight == c->rays_cap) { /* grow the ring, oldest first */
    uint32_t cap = c->rays_cap ? 2 * c->rays_cap : 16;
    uint32_t *ring = malloc(cap * sizeof(*ring));
    if (ring == NULL)
      return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    for (uint32_t i = 0; i < c->in_flight; i++)
      ring[i] = c->rays[(c->rays_head + i) % c->rays_cap];
    free(c->rays);
    c->rays = ring;
    c->rays_cap = cap;
    c->rays_head = 0;
  }
  struct iovec data[2] = {{(void *)batch->origins, 12 * batch->n},
                          {(void *)batch->directions, 12 * batch->n}};
  rt_code_t rc = send_frame(c, RT_MSG_BUILD_REQUEST, meta, meta_len, data, 2,
                            24 * (uint64_t)batch->n, request_id, err);
  if (rc == RT_EOK)
    c->rays[(c->rays_head + c->in_flight++) % c->rays_cap] =
        (uint32_t)batch->n;
  return rc;
}

/* Where each array of a BuildResponse goes in the tree, its element size
 * and the element count its tree's counts call for. */
static void **tree_slot(rt_tree_t *t, const char *name, unsigned *elem,
                        uint64_t *expect) {
#define XX(field, type, dtype, n, per, want)                                   \
  if (!strcmp(name, #field)) {                                                 \
    *elem = sizeof(type);                                                      \
    *expect = (uint64_t)(per) * t->n;                                          \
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
      return rt_set_error(err, RT_EPROTOCOL,
                          "array %s holds %llu elements, expected %llu",
                          a->name, (unsigned long long)a->count,
                          (unsigned long long)expect);
    if (a->count > data_len / elem || a->offset < at ||
        a->offset > data_len || a->count * elem > data_len - a->offset)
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

rt_code_t rt_client_send_build(rt_client_t *c, const rt_batch_t *batch,
                               const rt_options_t *opt, uint32_t *request_id,
                               rt_error_t *err) {
  rt_code_t rc = begin(c, err);
  return rc != RT_EOK ? rc : send_build(c, batch, opt, request_id, err);
}

/* rt_client_recv_build within the call begun already. */
static rt_code_t recv_build(rt_client_t *c, uint32_t *request_id,
                            rt_tree_t *out, rt_error_t *err) {
  rt_code_t rc;
  if (rt_client_in_flight(c) == 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "no build request is in flight: call "
                        "rt_client_send_build first");
  rt_frame_header_t h = {0};
  uint8_t *meta = NULL;
  /* Whatever comes answers the oldest build: it leaves the ring. */
  uint32_t n_sent = c->rays[c->rays_head];
  c->rays_head = (c->rays_head + 1) % c->rays_cap;
  c->in_flight--;
  rc = recv_head(c, &h, &meta, err);
  if (request_id)
    *request_id = h.request_id;
  if (rc != RT_EOK)
    return rc;
  Raytree__BuildResponse *r = NULL;
  if (h.type != RT_MSG_BUILD_RESPONSE ||
      (r = raytree__build_response__unpack(NULL, h.meta_len, meta)) == NULL ||
      r->n_root_bounds != RT_ROOTS * 2 * RT_DIMS) {
    free(meta);
    if (r)
      raytree__build_response__free_unpacked(r, NULL);
    rt_set_error(err, RT_EPROTOCOL,
                 "expected a BuildResponse, got frame type %u (%s)", h.type,
                 rt_msg_type_name(h.type));
    return broke(c, RT_EPROTOCOL, err);
  }
  free(meta);
  if (r->n_rays != n_sent || r->n_valid > r->n_rays) {
    rt_set_error(err, RT_EPROTOCOL,
                 "an answer for %u rays (%u valid) to a request of %u rays: "
                 "this is not the answer to that request",
                 r->n_rays, r->n_valid, n_sent);
    raytree__build_response__free_unpacked(r, NULL);
    return broke(c, RT_EPROTOCOL, err);
  }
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
  rc = read_arrays(c, r, h.data_len, out, err);
  raytree__build_response__free_unpacked(r, NULL);
  if (rc != RT_EOK) {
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
  rc = rt_set_error(err, RT_EINVALID_ARGUMENT, "raytreed has no counter named "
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
