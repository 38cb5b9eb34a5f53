/* Raw frames for the tests (frames.h). */
#include "tests/support/frames.h"

#include <errno.h>
#include <poll.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#include <cmocka.h>

#include "proto/frame.h"
#include "proto/raytree.pb-c.h"
#include "proto/util.h"

int rt_raw_write(int fd, const void *buf, size_t len) {
  const char *p = buf;
  while (len > 0) {
    ssize_t w = send(fd, p, len, MSG_NOSIGNAL);
    if (w < 0 && errno == EINTR)
      continue;
    if (w <= 0)
      return -1;
    p += w;
    len -= (size_t)w;
  }
  return 0;
}

int rt_raw_read_exact(int fd, void *buf, size_t len) {
  char *p = buf;
  while (len > 0) {
    ssize_t r = read(fd, p, len);
    if (r < 0 && errno == EINTR)
      continue;
    if (r <= 0)
      return -1;
    p += r;
    len -= (size_t)r;
  }
  return 0;
}

int rt_raw_read_frame(int fd, unsigned *type, char *code, size_t code_len) {
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h;
  if (rt_raw_read_exact(fd, hdr, sizeof(hdr)) < 0 ||
      rt_frame_header_read(hdr, &h, NULL) != RT_EOK)
    return -1;
  uint8_t *body = malloc(h.meta_len + h.data_len + 1);
  if (body == NULL ||
      rt_raw_read_exact(fd, body, h.meta_len + h.data_len) < 0) {
    free(body);
    return -1;
  }
  *type = h.type;
  if (code && code_len)
    code[0] = '\0';
  if (h.type == RT_MSG_ERROR && code) {
    Raytree__Error *e = raytree__error__unpack(NULL, h.meta_len, body);
    if (e) {
      snprintf(code, code_len, "%s", e->code);
      raytree__error__free_unpacked(e, NULL);
    }
  }
  free(body);
  return 0;
}

int rt_raw_closed(int fd, int timeout_ms) {
  struct pollfd p = {fd, POLLIN, 0};
  double t0 = rt_now_s();
  while ((rt_now_s() - t0) * 1e3 < timeout_ms) {
    int r = poll(&p, 1, 50);
    if (r > 0) {
      char buf[4096];
      ssize_t n = read(fd, buf, sizeof(buf));
      if (n == 0 || (n < 0 && errno != EINTR && errno != EAGAIN))
        return 1;
    }
  }
  return 0;
}

int rt_raw_send_bytes(int sock, const void *bytes, size_t len, const int *fds,
                      int n_fds) {
  struct iovec iov = {(void *)bytes, len};
  union {
    char buf[CMSG_SPACE(253 * sizeof(int))]; /* SCM_MAX_FD */
    struct cmsghdr align;
  } ctl;
  struct msghdr m = {0};
  m.msg_iov = &iov;
  m.msg_iovlen = 1;
  if (n_fds > 0) {
    memset(&ctl, 0, sizeof(ctl));
    m.msg_control = ctl.buf;
    m.msg_controllen = CMSG_SPACE(n_fds * sizeof(int));
    struct cmsghdr *cm = CMSG_FIRSTHDR(&m);
    cm->cmsg_level = SOL_SOCKET;
    cm->cmsg_type = SCM_RIGHTS;
    cm->cmsg_len = CMSG_LEN(n_fds * sizeof(int));
    memcpy(CMSG_DATA(cm), fds, n_fds * sizeof(int));
  }
  return sendmsg(sock, &m, MSG_NOSIGNAL) == (ssize_t)len ? 0 : -1;
}

int rt_raw_send(int sock, unsigned type, uint32_t id, const void *meta,
                size_t meta_len, const int *fds, int n_fds) {
  uint8_t *frame = malloc(RT_FRAME_HEADER_SIZE + meta_len);
  if (frame == NULL)
    return -1;
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, id,
                         (uint32_t)meta_len, 0};
  rt_frame_header_write(frame, &h);
  if (meta_len > 0)
    memcpy(frame + RT_FRAME_HEADER_SIZE, meta, meta_len);
  int rc = rt_raw_send_bytes(sock, frame, RT_FRAME_HEADER_SIZE + meta_len, fds,
                             n_fds);
  free(frame);
  return rc;
}

/* An answer's meta into a: an Error's code and message, a Region's id. */
static int decode_answer(rt_raw_answer_t *a, const uint8_t *meta, size_t len) {
  if (a->type == RT_MSG_ERROR) {
    Raytree__Error *e = raytree__error__unpack(NULL, len, meta);
    if (e == NULL)
      return -1;
    snprintf(a->code, sizeof(a->code), "%s", e->code);
    snprintf(a->msg, sizeof(a->msg), "%s", e->message);
    raytree__error__free_unpacked(e, NULL);
  } else if (a->type == RT_MSG_REGION) {
    Raytree__Region *r = raytree__region__unpack(NULL, len, meta);
    if (r == NULL)
      return -1;
    a->region = r->region;
    a->size = r->size;
    raytree__region__free_unpacked(r, NULL);
  }
  return 0;
}

int rt_raw_read_answer(int sock, rt_raw_answer_t *a) {
  memset(a, 0, sizeof(*a));
  uint8_t hdr[RT_FRAME_HEADER_SIZE];
  rt_frame_header_t h;
  if (rt_raw_read_exact(sock, hdr, sizeof(hdr)) < 0 ||
      rt_frame_header_read(hdr, &h, NULL) != RT_EOK)
    return -1;
  uint8_t *meta = malloc(h.meta_len + 1);
  if (meta == NULL || rt_raw_read_exact(sock, meta, h.meta_len) < 0) {
    free(meta);
    return -1;
  }
  a->type = h.type;
  a->request_id = h.request_id;
  a->data_len = h.data_len;
  int rc = decode_answer(a, meta, h.meta_len);
  free(meta);
  for (uint64_t left = h.data_len; rc == 0 && left > 0;) {
    char skip[4096];
    size_t part = left < sizeof(skip) ? (size_t)left : sizeof(skip);
    rc = rt_raw_read_exact(sock, skip, part);
    left -= part;
  }
  return rc;
}

rt_raw_answer_t rt_raw_register(int sock, const int *fds, int n_fds,
                                uint64_t size) {
  Raytree__RegisterRegion m = RAYTREE__REGISTER_REGION__INIT;
  m.has_size = size != 0;
  m.size = size;
  uint8_t meta[32];
  size_t len = raytree__register_region__pack(&m, meta);
  rt_raw_answer_t a;
  if (rt_raw_send(sock, RT_MSG_REGISTER_REGION, 5, meta, len, fds, n_fds) < 0 ||
      rt_raw_read_answer(sock, &a) < 0)
    fail_msg("a registration's connection broke");
  return a;
}

rt_raw_answer_t rt_raw_unregister(int sock, uint32_t region) {
  Raytree__UnregisterRegion u = RAYTREE__UNREGISTER_REGION__INIT;
  u.region = region;
  uint8_t meta[16];
  size_t len = raytree__unregister_region__pack(&u, meta);
  rt_raw_answer_t a;
  if (rt_raw_send(sock, RT_MSG_UNREGISTER_REGION, 6, meta, len, NULL, 0) < 0 ||
      rt_raw_read_answer(sock, &a) < 0)
    fail_msg("an unregistration's connection broke");
  return a;
}

void rt_expect_error(rt_raw_answer_t a, const char *code, const char *text) {
  if (a.type != RT_MSG_ERROR || strcmp(a.code, code) ||
      strstr(a.msg, text) == NULL)
    fail_msg("expected %s with \"%s\", got type %u %s: %s", code, text, a.type,
             a.code, a.msg);
}

void rt_expect_alive(int sock) {
  rt_raw_answer_t a;
  if (rt_raw_send(sock, RT_MSG_PING, 9, NULL, 0, NULL, 0) < 0 ||
      rt_raw_read_answer(sock, &a) < 0 || a.type != RT_MSG_PONG)
    fail_msg("a Ping got no Pong: the connection is not usable");
}
