#include "proto/codec.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "proto/raytree.pb-c.h"
#include "raytree/version.h"

/* Zeros to pad each array of a data section to RT_FRAME_ALIGN. */
static const uint8_t zero_pad[RT_FRAME_ALIGN];

/* Copies a decoded Options into opt; -1 with err when an enum is not one
 * of its values (the message is still alive: its values go in the text). */
static rt_code_t options_from(const Raytree__Options *o, rt_options_t *opt,
                              rt_error_t *err) {
  if ((unsigned)o->uv_bounds > RAYTREE__UV_BOUNDS__UV_FULL)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "uv_bounds must be UV_TIGHT (0) or UV_FULL (1), got %d",
                        (int)o->uv_bounds);
  if ((unsigned)o->invalid > RAYTREE__INVALID_POLICY__INVALID_SEPARATE)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "invalid must be INVALID_REJECT (0) or "
                        "INVALID_SEPARATE (1), got %d",
                        (int)o->invalid);
  if ((unsigned)o->leaf_order > RAYTREE__LEAF_ORDER__LEAF_ORDER_INDEX)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "leaf_order must be LEAF_ORDER_KEY (0) or "
                        "LEAF_ORDER_INDEX (1), got %d",
                        (int)o->leaf_order);
  opt->leaf_size = o->leaf_size;
  opt->max_depth = o->max_depth;
  opt->leaf_order = o->leaf_order == RAYTREE__LEAF_ORDER__LEAF_ORDER_INDEX
                        ? RT_LEAF_ORDER_INDEX
                        : RT_LEAF_ORDER_KEY;
  opt->uv_bounds =
      o->uv_bounds == RAYTREE__UV_BOUNDS__UV_FULL ? RT_UV_FULL : RT_UV_TIGHT;
  opt->invalid = o->invalid == RAYTREE__INVALID_POLICY__INVALID_SEPARATE
                     ? RT_INVALID_SEPARATE
                     : RT_INVALID_REJECT;
  opt->want = (o->want_nodes ? RT_WANT_NODES : 0) |
              (o->want_leaves ? RT_WANT_LEAVES : 0) |
              (o->want_node_bounds ? RT_WANT_NODE_BOUNDS : 0);
  return RT_EOK;
}

/* Reads a varint at *at (before end); 0, or -1 when it is cut short or
 * longer than 10 bytes. */
static int read_varint(const uint8_t **at, const uint8_t *end, uint64_t *v) {
  *v = 0;
  for (int shift = 0; shift < 70 && *at < end; shift += 7) {
    uint8_t b = *(*at)++;
    *v |= (uint64_t)(b & 0x7f) << shift;
    if (!(b & 0x80))
      return 0;
  }
  return -1;
}

/* Counts the fields of a message of type desc in [at, end), and of the
 * messages nested in it, into *fields; stops with -1 once they pass
 * RT_MAX_META_FIELDS or the bytes are not protobuf's wire format. protobuf-c
 * allocates for every field, an unknown one too, so a 1 MiB meta of 350,000
 * tiny fields would cost the loop thread some 20 ms a frame: this walk
 * bounds that cost before anything is allocated. */
static int count_fields(const ProtobufCMessageDescriptor *desc,
                        const uint8_t *at, const uint8_t *end,
                        unsigned *fields) {
  while (at < end) {
    uint64_t tag, len;
    if (read_varint(&at, end, &tag) < 0 || ++*fields > RT_MAX_META_FIELDS)
      return -1;
    switch (tag & 7) {
    case 0: /* varint */
      if (read_varint(&at, end, &len) < 0)
        return -1;
      break;
    case 1: /* 64-bit */
      len = 8;
      goto skip;
    case 5: /* 32-bit */
      len = 4;
      goto skip;
    case 2: { /* length-delimited: a nested message is counted too */
      if (read_varint(&at, end, &len) < 0 || len > (uint64_t)(end - at))
        return -1;
      const ProtobufCFieldDescriptor *f =
          tag >> 3 <= UINT32_MAX ? protobuf_c_message_descriptor_get_field(
                                       desc, (unsigned)(tag >> 3))
                                 : NULL;
      if (f != NULL && f->type == PROTOBUF_C_TYPE_MESSAGE &&
          count_fields(f->descriptor, at, at + len, fields) < 0)
        return -1;
    skip:
      if (len > (uint64_t)(end - at))
        return -1;
      at += len;
      break;
    }
    default: /* groups: not used by this protocol */
      return -1;
    }
  }
  return 0;
}

/* RT_EOK when a meta of type desc may be unpacked: at most
 * RT_MAX_META_FIELDS fields; else RT_EPROTOCOL with a message. Bytes that
 * are not the wire format are left to the decoder to refuse. */
static rt_code_t check_fields(const ProtobufCMessageDescriptor *desc,
                              const uint8_t *meta, size_t meta_len,
                              rt_error_t *err) {
  unsigned fields = 0;
  if (count_fields(desc, meta, meta + meta_len, &fields) == 0 ||
      fields <= RT_MAX_META_FIELDS)
    return RT_EOK;
  return rt_set_error(err, RT_EPROTOCOL,
                      "the %s meta holds more than %u fields: send only the "
                      "fields of proto/raytree.proto",
                      desc->short_name, RT_MAX_META_FIELDS);
}

/* The checks run in the order of docs/PROTOCOL.md section 4.1: the ray
 * count, the data section's size, then the options. */
rt_code_t rt_proto_decode_build(const uint8_t *meta, size_t meta_len,
                                uint64_t data_len,
                                const rt_proto_limits_t *limits,
                                rt_options_t *opt, uint32_t *n_rays,
                                rt_error_t *err) {
  if (check_fields(&raytree__build_request__descriptor, meta, meta_len, err) !=
      RT_EOK)
    return RT_EPROTOCOL;
  Raytree__BuildRequest *req =
      raytree__build_request__unpack(NULL, meta_len, meta);
  if (req == NULL)
    return rt_set_error(err, RT_EPROTOCOL,
                        "cannot decode the BuildRequest message (%zu bytes): "
                        "send a raytree.BuildRequest of proto/raytree.proto",
                        meta_len);
  rt_code_t rc = RT_EOK;
  rt_options_default(opt);
  *n_rays = req->n_rays;
  if (req->n_rays > limits->max_rays)
    rc = rt_set_error(err, RT_ETOO_LARGE,
                      "%u rays in one request; this daemon takes at most %u "
                      "(--max-rays): split the batch",
                      req->n_rays, limits->max_rays);
  else if (data_len != 24 * (uint64_t)req->n_rays)
    rc = rt_set_error(err, RT_EINVALID_ARGUMENT,
                      "n_rays is %u, so the data section must hold 24 * %u = "
                      "%llu bytes (origins, then directions, as float32 "
                      "triples); it holds %llu",
                      req->n_rays, req->n_rays,
                      (unsigned long long)(24 * (uint64_t)req->n_rays),
                      (unsigned long long)data_len);
  else if (req->options != NULL)
    rc = options_from(req->options, opt, err);
  if (rc == RT_EOK)
    rc = rt_options_check(opt, err);
  raytree__build_request__free_unpacked(req, NULL);
  return rc;
}

/* Packs msg behind a header into a fresh out->head. */
static rt_code_t encode_meta(const ProtobufCMessage *msg, unsigned type,
                             uint32_t request_id, uint64_t data_len,
                             rt_encoded_t *out) {
  size_t meta_len = protobuf_c_message_get_packed_size(msg);
  out->head = malloc(RT_FRAME_HEADER_SIZE + meta_len);
  if (out->head == NULL)
    return RT_EOUT_OF_MEMORY;
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, (uint16_t)type, request_id,
                         (uint32_t)meta_len, data_len};
  rt_frame_header_write(out->head, &h);
  protobuf_c_message_pack(msg, out->head + RT_FRAME_HEADER_SIZE);
  out->head_len = RT_FRAME_HEADER_SIZE + meta_len;
  out->data_len = data_len;
  return RT_EOK;
}

/* The tree's arrays present, each with its place in the answer: offsets
 * from `base`, each array padded to RT_FRAME_ALIGN. Returns their count;
 * *end is the byte after the last padded array. */
typedef struct {
  const char *name, *dtype;
  const void *base;
  uint64_t count, bytes, offset;
} placed_array_t;
enum {
#define XX(...) +1
  N_TREE_ARRAYS = 0 RT_TREE_ARRAY_MAP(XX)
#undef XX
};

static size_t place_arrays(const rt_tree_t *t, uint64_t base,
                           placed_array_t *out, uint64_t *end) {
  placed_array_t all[] = {
#define XX(name, type, dtype, n, per, want)                                    \
  {#name,                                                                      \
   dtype,                                                                      \
   t->name,                                                                    \
   (uint64_t)(per)*t->n,                                                       \
   (uint64_t)(per)*t->n * sizeof(type),                                        \
   0},
      RT_TREE_ARRAY_MAP(XX)
#undef XX
  };
  size_t n = 0;
  uint64_t offset = base;
  for (size_t i = 0; i < N_TREE_ARRAYS; i++) {
    if (all[i].base == NULL)
      continue; /* not asked for */
    out[n] = all[i];
    out[n++].offset = offset;
    offset += rt_frame_align(all[i].bytes);
  }
  *end = offset;
  return n;
}

/* Encodes the BuildResponse meta of t with arrays placed as `placed`. */
static rt_code_t encode_tree_meta(const rt_tree_t *t, const placed_array_t *pl,
                                  size_t n_arr, unsigned type, int region,
                                  uint32_t region_id, uint32_t request_id,
                                  double server_s, uint64_t data_len,
                                  rt_encoded_t *out, rt_error_t *err) {
  Raytree__Array msg_arrays[N_TREE_ARRAYS], *arr_ptrs[N_TREE_ARRAYS];
  for (size_t i = 0; i < n_arr; i++) {
    raytree__array__init(&msg_arrays[i]);
    msg_arrays[i].name = (char *)pl[i].name;
    msg_arrays[i].dtype = (char *)pl[i].dtype;
    msg_arrays[i].offset = pl[i].offset;
    msg_arrays[i].count = pl[i].count;
    arr_ptrs[i] = &msg_arrays[i];
  }
  const char *phase_names[] = {
#define XX(name) #name,
      RT_PHASE_MAP(XX)
#undef XX
  };
  double phase_s[] = {
#define XX(name) t->timings.name,
      RT_PHASE_MAP(XX)
#undef XX
  };
  enum { N_PHASES = sizeof(phase_s) / sizeof(*phase_s) };
  Raytree__Timing timings[N_PHASES + 1], *tim_ptrs[N_PHASES + 1];
  for (size_t i = 0; i <= N_PHASES; i++) {
    raytree__timing__init(&timings[i]);
    timings[i].phase = (char *)(i < N_PHASES ? phase_names[i] : "server");
    timings[i].seconds = i < N_PHASES ? phase_s[i] : server_s;
    tim_ptrs[i] = &timings[i];
  }
  Raytree__BuildResponse resp = RAYTREE__BUILD_RESPONSE__INIT;
  resp.n_rays = t->n_rays;
  resp.n_valid = t->n_valid;
  resp.n_nodes = t->n_nodes;
  resp.n_leaves = t->n_leaves;
  resp.n_invalid = t->n_invalid;
  resp.depth = t->depth;
  resp.n_root_bounds = RT_ROOTS * 2 * RT_DIMS;
  resp.root_bounds = (float *)&t->root_bounds[0][0][0];
  resp.n_arrays = n_arr;
  resp.arrays = arr_ptrs;
  resp.n_timings = N_PHASES + 1;
  resp.timings = tim_ptrs;
  resp.has_region = region;
  resp.region = region_id;
  if (encode_meta(&resp.base, type, request_id, data_len, out))
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory for an answer");
  return RT_EOK;
}

rt_code_t rt_proto_encode_tree(const rt_tree_t *t, uint32_t request_id,
                               double server_s, rt_encoded_t *out,
                               rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  placed_array_t pl[N_TREE_ARRAYS];
  uint64_t end;
  size_t n_arr = place_arrays(t, 0, pl, &end);
  for (size_t i = 0; i < n_arr; i++) {
    if (pl[i].bytes > 0) {
      out->part[out->n_parts].base = pl[i].base;
      out->part[out->n_parts++].len = (size_t)pl[i].bytes;
    }
    uint64_t padded = rt_frame_align(pl[i].bytes);
    if (padded > pl[i].bytes) {
      out->part[out->n_parts].base = zero_pad;
      out->part[out->n_parts++].len = (size_t)(padded - pl[i].bytes);
    }
  }
  return encode_tree_meta(t, pl, n_arr, RT_MSG_BUILD_RESPONSE, 0, 0, request_id,
                          server_s, end, out, err);
}

uint64_t rt_proto_tree_bytes(const rt_tree_t *t) {
  placed_array_t pl[N_TREE_ARRAYS];
  uint64_t end;
  place_arrays(t, 0, pl, &end);
  return end;
}

rt_code_t rt_proto_encode_tree_into(const rt_tree_t *t, uint32_t request_id,
                                    double server_s,
                                    const rt_proto_out_area_t *area,
                                    rt_encoded_t *out, rt_error_t *err) {
  memset(out, 0, sizeof(*out));
  placed_array_t pl[N_TREE_ARRAYS];
  uint64_t end;
  size_t n_arr = place_arrays(t, area->offset, pl, &end);
  uint64_t need = end - area->offset;
  if (need > area->size)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the answer's arrays take %llu bytes; out_size gives "
                        "%llu: give an output area of at least %llu bytes",
                        (unsigned long long)need,
                        (unsigned long long)area->size,
                        (unsigned long long)need);
  for (size_t i = 0; i < n_arr; i++) {
    uint8_t *dst = area->base + pl[i].offset;
    /* An array the engine wrote in place already (perm, rt_engine_build_
     * into) is not copied; memmove, should one ever lie elsewhere in the
     * area. */
    if (pl[i].bytes > 0 && dst != (const uint8_t *)pl[i].base)
      memmove(dst, pl[i].base, (size_t)pl[i].bytes);
    uint64_t padded = rt_frame_align(pl[i].bytes);
    memset(dst + pl[i].bytes, 0, (size_t)(padded - pl[i].bytes));
  }
  return encode_tree_meta(t, pl, n_arr, RT_MSG_BUILD_SHM_RESPONSE, 1,
                          area->region, request_id, server_s, 0, out, err);
}

rt_code_t rt_proto_decode_shm_build(const uint8_t *meta, size_t meta_len,
                                    const rt_proto_limits_t *limits,
                                    rt_proto_shm_build_t *req,
                                    rt_options_t *opt, rt_error_t *err) {
  if (check_fields(&raytree__shm_build_request__descriptor, meta, meta_len,
                   err) != RT_EOK)
    return RT_EPROTOCOL;
  Raytree__ShmBuildRequest *m =
      raytree__shm_build_request__unpack(NULL, meta_len, meta);
  if (m == NULL)
    return rt_set_error(err, RT_EPROTOCOL,
                        "cannot decode the ShmBuildRequest message (%zu "
                        "bytes): send a raytree.ShmBuildRequest of "
                        "proto/raytree.proto with every required field",
                        meta_len);
  rt_code_t rc = RT_EOK;
  rt_options_default(opt);
  req->region = m->region;
  req->n_rays = m->n_rays;
  req->origins_offset = m->origins_offset;
  req->directions_offset = m->directions_offset;
  req->out_offset = m->out_offset;
  req->out_size = m->out_size;
  if (m->n_rays > limits->max_rays)
    rc = rt_set_error(err, RT_ETOO_LARGE,
                      "%u rays in one request; this daemon takes at most %u "
                      "(--max-rays): split the batch",
                      m->n_rays, limits->max_rays);
  else if (m->options != NULL)
    rc = options_from(m->options, opt, err);
  if (rc == RT_EOK)
    rc = rt_options_check(opt, err);
  raytree__shm_build_request__free_unpacked(m, NULL);
  return rc;
}

rt_code_t rt_proto_decode_register(const uint8_t *meta, size_t meta_len,
                                   uint64_t *size, rt_error_t *err) {
  if (check_fields(&raytree__register_region__descriptor, meta, meta_len,
                   err) != RT_EOK)
    return RT_EPROTOCOL;
  Raytree__RegisterRegion *m =
      raytree__register_region__unpack(NULL, meta_len, meta);
  if (m == NULL)
    return rt_set_error(err, RT_EPROTOCOL,
                        "cannot decode the RegisterRegion message (%zu "
                        "bytes)",
                        meta_len);
  *size = m->has_size ? m->size : 0;
  raytree__register_region__free_unpacked(m, NULL);
  return RT_EOK;
}

rt_code_t rt_proto_decode_unregister(const uint8_t *meta, size_t meta_len,
                                     uint32_t *region, rt_error_t *err) {
  if (check_fields(&raytree__unregister_region__descriptor, meta, meta_len,
                   err) != RT_EOK)
    return RT_EPROTOCOL;
  Raytree__UnregisterRegion *m =
      raytree__unregister_region__unpack(NULL, meta_len, meta);
  if (m == NULL)
    return rt_set_error(err, RT_EPROTOCOL,
                        "cannot decode the UnregisterRegion message (%zu "
                        "bytes): it needs the field region",
                        meta_len);
  *region = m->region;
  raytree__unregister_region__free_unpacked(m, NULL);
  return RT_EOK;
}

rt_code_t rt_proto_encode_region(uint32_t region, uint64_t size,
                                 uint32_t request_id, rt_encoded_t *out) {
  memset(out, 0, sizeof(*out));
  Raytree__Region m = RAYTREE__REGION__INIT;
  m.region = region;
  m.size = size;
  return encode_meta(&m.base, RT_MSG_REGION, request_id, 0, out);
}

rt_code_t rt_proto_encode_error(rt_code_t code, const char *message,
                                uint32_t request_id, rt_encoded_t *out) {
  memset(out, 0, sizeof(*out));
  Raytree__Error e = RAYTREE__ERROR__INIT;
  e.code = (char *)rt_code_name(code);
  e.message = (char *)message;
  return encode_meta(&e.base, RT_MSG_ERROR, request_id, 0, out);
}

rt_code_t rt_proto_encode_pong(const uint8_t *meta, size_t meta_len,
                               uint32_t request_id, rt_encoded_t *out) {
  memset(out, 0, sizeof(*out));
  out->head = malloc(RT_FRAME_HEADER_SIZE + meta_len);
  if (out->head == NULL)
    return RT_EOUT_OF_MEMORY;
  rt_frame_header_t h = {RT_PROTOCOL_VERSION, RT_MSG_PONG, request_id,
                         (uint32_t)meta_len, 0};
  rt_frame_header_write(out->head, &h);
  if (meta_len > 0)
    memcpy(out->head + RT_FRAME_HEADER_SIZE, meta, meta_len);
  out->head_len = RT_FRAME_HEADER_SIZE + meta_len;
  return RT_EOK;
}

/* Fills msgs and ptrs (n each) with the named numbers. */
static void named_list(const rt_proto_named_t *v, size_t n, Raytree__Limit *lim,
                       Raytree__Limit **ptrs) {
  for (size_t i = 0; i < n; i++) {
    raytree__limit__init(&lim[i]);
    lim[i].name = (char *)v[i].name;
    lim[i].value = v[i].value;
    ptrs[i] = &lim[i];
  }
}

rt_code_t rt_proto_encode_info(const rt_proto_info_t *info, uint32_t request_id,
                               rt_encoded_t *out) {
  memset(out, 0, sizeof(*out));
  size_t n = info->n_limits;
  Raytree__Limit *lim = calloc(n ? n : 1, sizeof(*lim));
  Raytree__Limit **ptrs = calloc(n ? n : 1, sizeof(*ptrs));
  if (lim == NULL || ptrs == NULL) {
    free(lim), free(ptrs);
    return RT_EOUT_OF_MEMORY;
  }
  named_list(info->limits, n, lim, ptrs);
  static char *options[] = {"leaf_size",        "max_depth",  "uv_bounds",
                            "invalid",          "want_nodes", "want_leaves",
                            "want_node_bounds", "leaf_order", "shm"};
  Raytree__Info msg = RAYTREE__INFO__INIT;
  msg.version = RT_VERSION;
  msg.protocol_version = RT_PROTOCOL_VERSION;
  msg.device_name = (char *)info->device_name;
  msg.device_type = info->device_is_gpu ? "GPU" : "CPU";
  msg.n_limits = n;
  msg.limits = ptrs;
  msg.n_options = sizeof(options) / sizeof(*options);
  msg.options = options;
  rt_code_t rc = encode_meta(&msg.base, RT_MSG_INFO, request_id, 0, out);
  free(lim), free(ptrs);
  return rc;
}

rt_code_t rt_proto_encode_stats(const rt_proto_stats_t *st, uint32_t request_id,
                                rt_encoded_t *out) {
  memset(out, 0, sizeof(*out));
  size_t n = st->n_counters;
  /* Counter and Limit are the same shape (name, value), two messages. */
  Raytree__Counter *cnt = calloc(n ? n : 1, sizeof(*cnt));
  Raytree__Counter **ptrs = calloc(n ? n : 1, sizeof(*ptrs));
  if (cnt == NULL || ptrs == NULL) {
    free(cnt), free(ptrs);
    return RT_EOUT_OF_MEMORY;
  }
  for (size_t i = 0; i < n; i++) {
    raytree__counter__init(&cnt[i]);
    cnt[i].name = (char *)st->counters[i].name;
    cnt[i].value = st->counters[i].value;
    ptrs[i] = &cnt[i];
  }
  Raytree__Stats msg = RAYTREE__STATS__INIT;
  msg.n_counters = n;
  msg.counters = ptrs;
  msg.queue_depth = st->queue_depth;
  msg.connections = st->connections;
  msg.n_latency_bounds_ms = st->n_buckets;
  msg.latency_bounds_ms = (double *)st->latency_bounds_ms;
  msg.n_latency_counts = st->n_buckets + 1;
  msg.latency_counts = (uint64_t *)st->latency_counts;
  msg.has_latency_sum_ms = 1;
  msg.latency_sum_ms = st->latency_sum_ms;
  msg.uptime_s = st->uptime_s;
  rt_code_t rc = encode_meta(&msg.base, RT_MSG_STATS, request_id, 0, out);
  free(cnt), free(ptrs);
  return rc;
}

void rt_encoded_free(rt_encoded_t *out) {
  free(out->head);
  out->head = NULL;
}
