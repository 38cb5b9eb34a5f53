#include "proto/frame.h"

#include <string.h>

static void put16(uint8_t *p, uint16_t v) {
  p[0] = (uint8_t)v;
  p[1] = (uint8_t)(v >> 8);
}

static void put32(uint8_t *p, uint32_t v) {
  for (int i = 0; i < 4; i++)
    p[i] = (uint8_t)(v >> (8 * i));
}

static void put64(uint8_t *p, uint64_t v) {
  for (int i = 0; i < 8; i++)
    p[i] = (uint8_t)(v >> (8 * i));
}

static uint16_t get16(const uint8_t *p) {
  return (uint16_t)(p[0] | (p[1] << 8));
}

static uint32_t get32(const uint8_t *p) {
  uint32_t v = 0;
  for (int i = 3; i >= 0; i--)
    v = (v << 8) | p[i];
  return v;
}

static uint64_t get64(const uint8_t *p) {
  uint64_t v = 0;
  for (int i = 7; i >= 0; i--)
    v = (v << 8) | p[i];
  return v;
}

void rt_frame_header_write(uint8_t *buf, const rt_frame_header_t *h) {
  memcpy(buf, RT_FRAME_MAGIC, 4);
  put16(buf + 4, h->version);
  put16(buf + 6, h->type);
  put32(buf + 8, h->request_id);
  put32(buf + 12, h->meta_len);
  put64(buf + 16, h->data_len);
}

rt_code_t rt_frame_header_read(const uint8_t *buf, rt_frame_header_t *h,
                               rt_error_t *err) {
  if (memcmp(buf, RT_FRAME_MAGIC, 4) != 0)
    return rt_set_error(err, RT_EPROTOCOL,
                        "bad frame magic %02x %02x %02x %02x: every frame "
                        "starts with the 4 bytes 'RTRE' (docs/PROTOCOL.md)",
                        buf[0], buf[1], buf[2], buf[3]);
  h->version = get16(buf + 4);
  h->type = get16(buf + 6);
  h->request_id = get32(buf + 8);
  h->meta_len = get32(buf + 12);
  h->data_len = get64(buf + 16);
  if (h->version != RT_PROTOCOL_VERSION)
    return rt_set_error(err, RT_EPROTOCOL,
                        "protocol version %u is not supported: this daemon "
                        "speaks version %d",
                        h->version, RT_PROTOCOL_VERSION);
  return RT_EOK;
}

const char *rt_msg_type_name(unsigned type) {
  switch (type) {
#define XX(name, number, kind)                                                 \
  case number:                                                                 \
    return #name;
    RT_MSG_MAP(XX)
#undef XX
  }
  return "UNKNOWN";
}
