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

typedef enum {
  RT_MSG_BUILD_REQUEST = 1,
  RT_MSG_BUILD_RESPONSE = 2,
  RT_MSG_ERROR = 3,
  RT_MSG_INFO_REQUEST = 4,
  RT_MSG_INFO = 5,
  RT_MSG_STATS_REQUEST = 6,
  RT_MSG_STATS = 7,
  RT_MSG_PING = 8,
  RT_MSG_PONG = 9,
  RT_MSG_REGISTER_REGION = 16,   /* one memfd with the frame (SCM_RIGHTS) */
  RT_MSG_REGION = 17,            /* answers 16 and 18 */
  RT_MSG_UNREGISTER_REGION = 18,
  RT_MSG_BUILD_SHM_REQUEST = 19, /* rays and answer in a region */
  RT_MSG_BUILD_SHM_RESPONSE = 20,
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
