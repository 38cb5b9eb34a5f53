#include "raytree/client.h"

#include <errno.h>
#include <limits.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <sys/un.h>
#include <unistd.h>

#include "frame.h"
#include "raytree.pb-c.h"

struct rt_client {
  int fd;           /* the connection */
  uint32_t next_id; /* request ids, counted up */
};

static rt_code_t io_error(rt_error_t *err, const char *what) {
  return rt_set_error(err, RT_EIO, "%s: %s", what,
                      errno ? strerror(errno)
                            : "the daemon closed the "
                              "connection");
}

/* The client of a connected socket fd (closed when this fails). */
static rt_client_t *client_new(int fd, rt_error_t *err) {
  rt_client_t *c = calloc(1, sizeof(*c));
  if (c == NULL) {
    close(fd);
    rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
    return NULL;
  }
  c->fd = fd;
  c->next_id = 1;
  return c;
}

rt_client_t *rt_client_connect(const char *path, rt_error_t *err) {
  struct sockaddr_un sa;
  if (strlen(path) >= sizeof(sa.sun_path)) {
    rt_set_error(err, RT_EINVALID_ARGUMENT, "socket path %s is too long", path);
    return NULL;
  }
  int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
  memset(&sa, 0, sizeof(sa));
  sa.sun_family = AF_UNIX;
  strcpy(sa.sun_path, path);
  if (fd < 0 || connect(fd, (struct sockaddr *)&sa, sizeof(sa)) < 0) {
    rt_set_error(err, RT_EIO,
                 "cannot connect to %s: %s (is raytreed running there?)", path,
                 strerror(errno));
    if (fd >= 0)
      close(fd);
    return NULL;
  }
  return client_new(fd, err);
}

rt_client_t *rt_client_connect_tcp(const char *host, int port,
                                   rt_error_t *err) {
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
    if (fd >= 0 && connect(fd, a->ai_addr, a->ai_addrlen) == 0)
      break;
    if (fd >= 0)
      close(fd);
    fd = -1;
  }
  freeaddrinfo(res);
  if (fd < 0) {
    rt_set_error(err, RT_EIO, "cannot connect to %s:%d: %s", host, port,
                 strerror(errno));
    return NULL;
  }
  int one = 1;
  setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof(one));
  return client_new(fd, err);
}

void rt_client_close(rt_client_t *c) {
  if (c == NULL)
    return;
  close(c->fd);
  free(c);
}

static rt_code_t write_all(rt_client_t *c, struct iovec *iov, int n,
                           rt_error_t *err) {
  while (n > 0) {
    /* sendmsg with MSG_NOSIGNAL: a daemon that hung up is an error code
     * for the caller, never a SIGPIPE that kills the renderer. */
    struct msghdr m = {0};
    m.msg_iov = iov;
    m.msg_iovlen = (size_t)(n > IOV_MAX ? IOV_MAX : n);
    ssize_t w = sendmsg(c->fd, &m, MSG_NOSIGNAL);
    if (w < 0) {
      if (errno == EINTR)
        continue;
      return io_error(err, "sending to raytreed");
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
    ssize_t r = read(c->fd, p, len);
    if (r < 0 && errno == EINTR)
      continue;
    if (r <= 0) {
      if (r == 0)
        errno = 0;
      return io_error(err, "reading from raytreed");
    }
    p += r;
    len -= (size_t)r;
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

static rt_code_t send_frame(rt_client_t *c, unsigned type, const void *meta,
                            size_t meta_len, struct iovec *data, int n_data,
                            uint64_t data_len, uint32_t *id, rt_error_t *err) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, c->next_id++,
                         (uint32_t)meta_len, data_len};
  rt_frame_header_write(hdr, &h);
  struct iovec iov[8];
  iov[0].iov_base = hdr;
  iov[0].iov_len = sizeof(hdr);
  iov[1].iov_base = (void *)meta;
  iov[1].iov_len = meta_len;
  for (int i = 0; i < n_data; i++)
    iov[2 + i] = data[i];
  if (id)
    *id = h.request_id;
  return write_all(c, iov, 2 + n_data, err);
}

/* Reads a header and its meta (malloc'ed into *meta). An Error frame is
 * turned into its code and message here. */
static rt_code_t recv_head(rt_client_t *c, rt_frame_header_t *h, uint8_t **meta,
                           rt_error_t *err) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_code_t rc = read_all(c, hdr, sizeof(hdr), err);
  if (rc != RT_EOK)
    return rc;
  if ((rc = rt_frame_header_read(hdr, h, err)) != RT_EOK)
    return rc;
  if (h->meta_len > (1u << 20)) /* the daemon's own limit: never more */
    return rt_set_error(err, RT_EPROTOCOL,
                        "an answer's meta of %u bytes is over 1 MiB: this is "
                        "not a raytreed answer",
                        h->meta_len);
  *meta = malloc((size_t)h->meta_len + 1);
  if (*meta == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
  if ((rc = read_all(c, *meta, h->meta_len, err)) != RT_EOK) {
    free(*meta);
    return rc;
  }
  if (h->type != RT_MSG_ERROR)
    return RT_EOK;
  Raytree__Error *e = raytree__error__unpack(NULL, h->meta_len, *meta);
  free(*meta);
  *meta = NULL;
  skip(c, h->data_len, err);
  if (e == NULL)
    return rt_set_error(err, RT_EPROTOCOL, "cannot decode an Error frame");
  rt_code_t code = rt_code_from_name(e->code);
  rt_set_error(err, code == RT_E_COUNT ? RT_EPROTOCOL : code, "%s: %s", e->code,
               e->message);
  raytree__error__free_unpacked(e, NULL);
  return err ? err->code : RT_EPROTOCOL;
}

rt_code_t rt_client_send_build(rt_client_t *c, const rt_batch_t *batch,
                               const rt_options_t *opt, uint32_t *request_id,
                               rt_error_t *err) {
  if (batch->n > UINT32_MAX)
    return rt_set_error(err, RT_ETOO_LARGE, "at most 2^32 - 1 rays a request");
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
  Raytree__BuildRequest req = RAYTREE__BUILD_REQUEST__INIT;
  req.n_rays = (uint32_t)batch->n;
  req.options = &o;
  uint8_t meta[128];
  size_t meta_len = raytree__build_request__pack(&req, meta);
  struct iovec data[2] = {{(void *)batch->origins, 12 * batch->n},
                          {(void *)batch->directions, 12 * batch->n}};
  return send_frame(c, RT_MSG_BUILD_REQUEST, meta, meta_len, data, 2,
                    24 * (uint64_t)batch->n, request_id, err);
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

rt_code_t rt_client_recv_build(rt_client_t *c, uint32_t *request_id,
                               rt_tree_t *out, rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  rt_frame_header_t h = {0};
  uint8_t *meta = NULL;
  rt_code_t rc = recv_head(c, &h, &meta, err);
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
    skip(c, h.data_len, err); /* keep the framing for the next answer */
    return rt_set_error(err, RT_EPROTOCOL,
                        "expected a BuildResponse, got frame type %u (%s)",
                        h.type, rt_msg_type_name(h.type));
  }
  free(meta);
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
  /* Read the data section in offset order, each array straight into its
   * own allocation. */
  qsort(r->arrays, r->n_arrays, sizeof(*r->arrays), by_offset);
  uint64_t at = 0;
  for (size_t i = 0; i < r->n_arrays && rc == RT_EOK; i++) {
    Raytree__Array *a = r->arrays[i];
    unsigned elem = 1;
    /* Never trust the sizes: each array must fit the data section and
     * hold exactly what the counts say, or the caller would read past it. */
    uint64_t expect = UINT64_MAX;
    void **slot = tree_slot(out, a->name, &elem, &expect);
    if (slot != NULL && a->count != expect) {
      rc = rt_set_error(
          err, RT_EPROTOCOL, "array %s holds %llu elements, expected %llu",
          a->name, (unsigned long long)a->count, (unsigned long long)expect);
      break;
    }
    uint64_t bytes = a->count * elem;
    if (a->count > h.data_len || a->offset < at || a->offset > h.data_len ||
        bytes > h.data_len - a->offset) {
      rc = rt_set_error(err, RT_EPROTOCOL, "array %s lies outside the data",
                        a->name);
      break;
    }
    if ((rc = skip(c, a->offset - at, err)) != RT_EOK)
      break;
    at = a->offset;
    if (slot == NULL || *slot != NULL) /* unknown, or twice: drop */
      continue;
    *slot = malloc(bytes ? bytes : 1);
    if (*slot == NULL) {
      rc = rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory");
      break;
    }
    rc = read_all(c, *slot, bytes, err);
    at += bytes;
  }
  if (rc == RT_EOK)
    rc = skip(c, h.data_len - at, err);
  raytree__build_response__free_unpacked(r, NULL);
  if (rc != RT_EOK)
    rt_tree_free(out);
  return rc;
}

rt_code_t rt_client_build(rt_client_t *c, const rt_batch_t *batch,
                          const rt_options_t *opt, rt_tree_t *out,
                          rt_error_t *err) {
  rt_code_t rc = rt_client_send_build(c, batch, opt, NULL, err);
  if (rc != RT_EOK) {
    memset(out, 0, sizeof(*out));
    return rc;
  }
  return rt_client_recv_build(c, NULL, out, err);
}

rt_code_t rt_client_ping(rt_client_t *c, rt_error_t *err) {
  rt_code_t rc = send_frame(c, RT_MSG_PING, NULL, 0, NULL, 0, 0, NULL, err);
  rt_frame_header_t h;
  uint8_t *meta = NULL;
  if (rc == RT_EOK && (rc = recv_head(c, &h, &meta, err)) == RT_EOK) {
    free(meta);
    skip(c, h.data_len, err); /* keep the framing if a Pong carries data */
    if (h.type != RT_MSG_PONG)
      rc = rt_set_error(err, RT_EPROTOCOL, "expected PONG, got %s",
                        rt_msg_type_name(h.type));
  }
  return rc;
}

/* Sends an empty request of `type` and unpacks the answer's meta with
 * `desc` (a message of proto/raytree.proto): *msg is the caller's to free
 * with protobuf_c_message_free_unpacked. */
static rt_code_t ask(rt_client_t *c, unsigned type,
                     const ProtobufCMessageDescriptor *desc,
                     ProtobufCMessage **msg, rt_error_t *err) {
  rt_frame_header_t h = {0};
  uint8_t *meta = NULL;
  rt_code_t rc = send_frame(c, type, NULL, 0, NULL, 0, 0, NULL, err);
  if (rc != RT_EOK || (rc = recv_head(c, &h, &meta, err)) != RT_EOK)
    return rc;
  skip(c, h.data_len, err);
  *msg = protobuf_c_message_unpack(desc, NULL, h.meta_len, meta);
  free(meta);
  if (*msg == NULL)
    return rt_set_error(err, RT_EPROTOCOL, "cannot decode %s", desc->name);
  return RT_EOK;
}

rt_code_t rt_client_stat(rt_client_t *c, const char *name, uint64_t *value,
                         rt_error_t *err) {
  ProtobufCMessage *msg;
  rt_code_t rc =
      ask(c, RT_MSG_STATS_REQUEST, &raytree__stats__descriptor, &msg, err);
  if (rc != RT_EOK)
    return rc;
  Raytree__Stats *s = (Raytree__Stats *)msg;
  rc = rt_set_error(err, RT_EINVALID_ARGUMENT, "no counter named %s", name);
  for (size_t i = 0; i < s->n_counters; i++)
    if (!strcmp(s->counters[i]->name, name)) {
      *value = s->counters[i]->value;
      rc = RT_EOK;
      rt_clear_error(err);
    }
  protobuf_c_message_free_unpacked(msg, NULL);
  return rc;
}

rt_code_t rt_client_device(rt_client_t *c, char *buf, size_t len,
                           rt_error_t *err) {
  ProtobufCMessage *msg;
  rt_code_t rc =
      ask(c, RT_MSG_INFO_REQUEST, &raytree__info__descriptor, &msg, err);
  if (rc != RT_EOK)
    return rc;
  snprintf(buf, len, "%s", ((Raytree__Info *)msg)->device_name);
  protobuf_c_message_free_unpacked(msg, NULL);
  return RT_EOK;
}
