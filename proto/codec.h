/* Decoding, validating and encoding the protocol's messages
 * (docs/PROTOCOL.md) with protobuf-c. No sockets: the daemon, the C client
 * and the fuzzer call these on bytes. */
#ifndef RT_CODEC_H
#define RT_CODEC_H

#include <stddef.h>
#include <stdint.h>

#include "proto/frame.h"
#include "raytree/tree.h"

/* An answer ready to write: `head` (header and meta, malloc'ed) and the
 * data section as borrowed parts, in order (tree arrays and padding). */
#define RT_MAX_PARTS 24
typedef struct {
  uint8_t *head;
  size_t head_len;
  struct {
    const void *base;
    size_t len;
  } part[RT_MAX_PARTS];
  int n_parts;
  uint64_t data_len;
} rt_encoded_t;

/* Limits the daemon enforces on a build request. */
typedef struct {
  uint32_t max_rays; /* --max-rays */
} rt_proto_limits_t;

/* Decodes and checks a BuildRequest meta whose frame has data_len bytes of
 * data: fills *opt and *n_rays. Checks in the order of docs/PROTOCOL.md
 * section 4.1 and returns the first failure: RT_EPROTOCOL (cannot decode),
 * RT_ETOO_LARGE (more rays than max_rays), RT_EINVALID_ARGUMENT (a data
 * section of the wrong size, then an option out of range), each with a
 * message that says what to change; or RT_EOK. */
rt_code_t rt_proto_decode_build(const uint8_t *meta, size_t meta_len,
                                uint64_t data_len,
                                const rt_proto_limits_t *limits,
                                rt_options_t *opt, uint32_t *n_rays,
                                rt_error_t *err);

/* Encodes the answer to a build: the arrays of t (which must outlive the
 * write), its root bounds and timings, plus `server_s` as the "server"
 * timing. Returns RT_EOK or RT_EOUT_OF_MEMORY. */
rt_code_t rt_proto_encode_tree(const rt_tree_t *t, uint32_t request_id,
                               double server_s, rt_encoded_t *out,
                               rt_error_t *err);

/* The bytes of t's arrays as an answer lays them out (each padded to
 * RT_FRAME_ALIGN): the data_len of its BuildResponse, and what an output
 * area in a region must hold for it. */
uint64_t rt_proto_tree_bytes(const rt_tree_t *t);

/* Where a shared-memory answer goes: the region (its id and the mapping's
 * first byte) and the output area in it, checked against the mapping by
 * the caller. */
typedef struct {
  uint32_t region;
  uint8_t *base;
  uint64_t offset, size;
} rt_proto_out_area_t;

/* Copies t's arrays into area (each at a multiple of RT_FRAME_ALIGN from
 * the region's start, padded with zeros) and encodes a BUILD_SHM_RESPONSE
 * whose arrays' offsets count from the region's first byte. Returns
 * RT_EINVALID_ARGUMENT (writing nothing) when the arrays do not fit, or
 * RT_EOUT_OF_MEMORY. */
rt_code_t rt_proto_encode_tree_into(const rt_tree_t *t, uint32_t request_id,
                                    double server_s,
                                    const rt_proto_out_area_t *area,
                                    rt_encoded_t *out, rt_error_t *err);

/* A decoded ShmBuildRequest: offsets as sent, not yet checked against any
 * region. */
typedef struct {
  uint32_t region, n_rays;
  uint64_t origins_offset, directions_offset, out_offset, out_size;
} rt_proto_shm_build_t;

/* Decodes and checks a ShmBuildRequest meta: RT_EPROTOCOL (cannot decode),
 * RT_ETOO_LARGE (more rays than max_rays), RT_EINVALID_ARGUMENT (an option
 * out of range), or RT_EOK. */
rt_code_t rt_proto_decode_shm_build(const uint8_t *meta, size_t meta_len,
                                    const rt_proto_limits_t *limits,
                                    rt_proto_shm_build_t *req,
                                    rt_options_t *opt, rt_error_t *err);

/* Decodes a RegisterRegion (*size 0 when it names none) or an
 * UnregisterRegion meta; RT_EPROTOCOL when it does not decode. */
rt_code_t rt_proto_decode_register(const uint8_t *meta, size_t meta_len,
                                   uint64_t *size, rt_error_t *err);
rt_code_t rt_proto_decode_unregister(const uint8_t *meta, size_t meta_len,
                                     uint32_t *region, rt_error_t *err);

/* Encodes a Region answer (REGISTER_REGION's and UNREGISTER_REGION's). */
rt_code_t rt_proto_encode_region(uint32_t region, uint64_t size,
                                 uint32_t request_id, rt_encoded_t *out);

/* Encodes an Error frame with the code's wire name and message. */
rt_code_t rt_proto_encode_error(rt_code_t code, const char *message,
                                uint32_t request_id, rt_encoded_t *out);

/* Encodes a Pong that echoes a Ping's meta bytes. */
rt_code_t rt_proto_encode_pong(const uint8_t *meta, size_t meta_len,
                               uint32_t request_id, rt_encoded_t *out);

/* One named number of an Info or Stats frame. */
typedef struct {
  const char *name;
  uint64_t value;
} rt_proto_named_t;

/* What an Info frame says: the limits in the order given (the daemon's
 * settings table, then the fixed limits of the contract). */
typedef struct {
  const char *device_name;
  int device_is_gpu;
  const rt_proto_named_t *limits;
  size_t n_limits;
} rt_proto_info_t;

rt_code_t rt_proto_encode_info(const rt_proto_info_t *info, uint32_t request_id,
                               rt_encoded_t *out);

/* What a Stats frame says. */
typedef struct {
  const rt_proto_named_t *counters;
  size_t n_counters;
  const double *latency_bounds_ms; /* n_buckets upper bounds */
  const uint64_t *latency_counts;  /* n_buckets + 1: the last overflows */
  size_t n_buckets;
  uint32_t queue_depth; /* jobs waiting or running on the device now */
  uint32_t connections; /* open now */
  double uptime_s;
  double latency_sum_ms; /* of every latency counted */
} rt_proto_stats_t;

rt_code_t rt_proto_encode_stats(const rt_proto_stats_t *st, uint32_t request_id,
                                rt_encoded_t *out);

/* Frees out->head; the parts are borrowed. */
void rt_encoded_free(rt_encoded_t *out);

/* Largest meta message accepted; the data section has its own limit. */
#define RT_MAX_META_BYTES (1u << 20)

/* Most fields, nested ones counted, in a request meta the daemon decodes
 * (every decoder above refuses more with RT_EPROTOCOL): its messages have
 * a dozen, so this leaves room for fields of later versions while bounding
 * what one frame costs to decode. A Ping's meta is echoed, never decoded. */
#define RT_MAX_META_FIELDS 256u

#endif
