/* The frame of the raytree protocol (docs/PROTOCOL.md): a fixed 24-byte
 * header, a protobuf "meta" message of meta_len bytes, and a data section of
 * data_len bytes of raw little-endian arrays. Shared by the daemon, the C
 * client and the fuzzer; knows nothing of sockets. */
#ifndef RT_FRAME_H
#define RT_FRAME_H

#include <stddef.h>
#include <stdint.h>

#include "raytree/error.h"

#define RT_FRAME_MAGIC "RTRE"
#define RT_PROTOCOL_VERSION 1
#define RT_FRAME_HEADER_SIZE 24
/* Data sections are laid out in arrays aligned to this many bytes. */
#define RT_FRAME_ALIGN 8

/* XX(name, number, kind): every frame type, the one list of them. kind
 * REQUEST: a client sends it and server/daemon/dispatch.c answers it with
 * handle_NAME (its dispatch table and its refusal of anything else come
 * from this list); ANSWER: the daemon sends it. The Python client's table
 * is checked against this one (client/python/tests/test_tables.py). */
/* clang-format off */
#define RT_MSG_MAP(XX)                                                         \
  XX(BUILD_REQUEST, 1, REQUEST)                                                \
  XX(BUILD_RESPONSE, 2, ANSWER)                                                \
  XX(ERROR, 3, ANSWER)                                                         \
  XX(INFO_REQUEST, 4, REQUEST)                                                 \
  XX(INFO, 5, ANSWER)                                                          \
  XX(STATS_REQUEST, 6, REQUEST)                                                \
  XX(STATS, 7, ANSWER)                                                         \
  XX(PING, 8, REQUEST)                                                         \
  XX(PONG, 9, ANSWER)                                                          \
  XX(REGISTER_REGION, 16, REQUEST) /* one memfd with it (SCM_RIGHTS) */       \
  XX(REGION, 17, ANSWER)           /* answers 16 and 18 */                    \
  XX(UNREGISTER_REGION, 18, REQUEST)                                           \
  XX(BUILD_SHM_REQUEST, 19, REQUEST) /* rays and answer in a region */        \
  XX(BUILD_SHM_RESPONSE, 20, ANSWER)
/* clang-format on */

typedef enum {
#define XX(name, number, kind) RT_MSG_##name = number,
  RT_MSG_MAP(XX)
#undef XX
} rt_msg_type_t;

typedef struct {
  uint16_t version;    /* RT_PROTOCOL_VERSION */
  uint16_t type;       /* rt_msg_type_t */
  uint32_t request_id; /* echoed in the answer */
  uint32_t meta_len;   /* bytes of the protobuf message */
  uint64_t data_len;   /* bytes of the data section */
} rt_frame_header_t;

/* Writes h into the first RT_FRAME_HEADER_SIZE bytes of buf. */
void rt_frame_header_write(uint8_t *buf, const rt_frame_header_t *h);

/* Reads a header from RT_FRAME_HEADER_SIZE bytes. Returns RT_EOK, or
 * RT_EPROTOCOL with err saying what is wrong (magic or version; the type
 * is the caller's to judge). */
rt_code_t rt_frame_header_read(const uint8_t *buf, rt_frame_header_t *h,
                               rt_error_t *err);

/* The name of a message type ("BUILD_REQUEST"), or "UNKNOWN". */
const char *rt_msg_type_name(unsigned type);

/* n rounded up to RT_FRAME_ALIGN. */
static inline uint64_t rt_frame_align(uint64_t n) {
  return (n + RT_FRAME_ALIGN - 1) / RT_FRAME_ALIGN * RT_FRAME_ALIGN;
}

#endif
