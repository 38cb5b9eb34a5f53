/* The daemon's settings: one list generates the config struct, its
 * defaults, the flag parser, the --help text and the Info limits. */
#ifndef RT_SETTINGS_H
#define RT_SETTINGS_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "proto/codec.h"
#include "server/daemon/log.h"
#include "server/engine/engine.h"

/* Derived defaults, applied after parsing when a setting is left at 0. */
#define RT_FRAME_BYTES_FOR(max_rays) (24ull * (max_rays) + (1u << 20))

/* XX(name, kind, default, lo, hi, info, metavar, shown, help): the field and
 * flag (--name with '-' for '_'); kind STR, OCTAL, U32, U64, SEC (seconds,
 * > 0), LEVEL (a log level) or FLAG (no value); numbers take [lo, hi]; info
 * says whether Info reports it: NONE, VALUE (under its name) or MS (seconds
 * as "NAME_ms"); shown: the default as --help prints it, NULL to print the
 * value. */
/* clang-format off */
#define RT_SETTINGS_MAP(XX)                                                    \
  XX(socket, STR, NULL, 0, 0, NONE, "PATH", "none",                            \
     "the Unix socket to serve on (required)")                                 \
  XX(socket_mode, OCTAL, 0600, 0, 0777, NONE, "OCTAL", "0600",                 \
     "permissions of the socket file")                                         \
  XX(tcp, STR, NULL, 0, 0, NONE, "[HOST:]PORT", "none",                        \
     "also serve TCP; loopback unless a host is named")                        \
  XX(device, STR, NULL, 0, 0, NONE, "SPEC", "first GPU, else first device",    \
     "cpu, gpu or PLATFORM:DEVICE")                                            \
  XX(max_rays, U32, 1u << 24, 1, RT_ENGINE_MAX_RAYS, VALUE, "N", NULL,         \
     "most rays in one build request")                                         \
  XX(max_frame_bytes, U64, 0, 64,                                              \
     RT_FRAME_BYTES_FOR(RT_ENGINE_MAX_RAYS), VALUE, "BYTES",                   \
     "24 * max_rays + 1 MiB", "largest frame (meta + data) read")              \
  XX(max_connections, U32, 256, 1, 1u << 20, VALUE, "N", NULL,                 \
     "connections open at once")                                               \
  XX(queue_depth, U32, 64, 1, 1u << 20, VALUE, "N", NULL,                      \
     "builds waiting for the device")                                          \
  XX(idle_timeout, SEC, 300, 0, 0, MS, "S", NULL,                              \
     "close a connection silent this long")                                    \
  XX(slow_timeout, SEC, 30, 0, 0, MS, "S", NULL,                               \
     "close one stuck mid-frame or not reading its answers this long")         \
  XX(max_inflight, U32, 32, 1, 1u << 20, VALUE, "N", NULL,                     \
     "unanswered requests per connection before reading stops")                \
  XX(max_queued_output, U64, 256ull << 20, 1, UINT64_MAX, VALUE, "BYTES",      \
     NULL, "answer bytes owed per connection before reading stops (less: "   \
     "a share of --max-output-bytes when many connections owe answers)")     \
  XX(max_buffered_bytes, U64, 4ull << 30, 1, UINT64_MAX, VALUE, "BYTES", NULL, \
     "request bytes held over all connections (at least one frame)")           \
  XX(frame_timeout, SEC, 30, 0, 0, MS, "S", NULL,                              \
     "a frame must be whole this long after its first byte, plus its size "    \
     "at --min-frame-rate")                                                    \
  XX(min_frame_rate, U64, 1u << 20, 1, UINT64_MAX, VALUE, "BYTES", NULL,       \
     "bytes per second a frame must average beyond --frame-timeout")           \
  XX(min_read_rate, U64, 64u << 10, 1, UINT64_MAX, VALUE, "BYTES", NULL,       \
     "bytes per second a client must read while answers wait for it")         \
  XX(max_connections_per_uid, U32, 0, 0, 1u << 20, VALUE, "N", "0: no cap",    \
     "Unix connections of one user id (SO_PEERCRED) open at once")             \
  XX(max_connections_per_ip, U32, 0, 0, 1u << 20, VALUE, "N", "0: no cap",     \
     "TCP connections from one IP address open at once")                       \
  XX(max_output_bytes, U64, 1ull << 30, 1, UINT64_MAX, VALUE, "BYTES", NULL,   \
     "answer bytes owed over all connections, every answer type; its last "   \
     "quarter only for connections that owe little; past it: BUSY")            \
  XX(max_build_bytes, U64, 0, 1u << 20, UINT64_MAX, VALUE, "BYTES",            \
     "3/4 of the RAM", "memory one build may need, by its estimate")           \
  XX(max_shm_bytes, U64, 1ull << 30, 1, UINT64_MAX, VALUE, "BYTES", NULL,      \
     "bytes of shared-memory regions one connection may have mapped")        \
  XX(max_regions, U32, 16, 1, 4096, VALUE, "N", NULL,                          \
     "shared-memory regions one connection may have registered")             \
  XX(log_level, LEVEL, RT_LOG_INFO, 0, 0, NONE, "LEVEL", "info",                         \
     "error, warn, info or debug, on stderr")                                  \
  XX(warm_rays, U32, 1u << 20, 0, RT_ENGINE_MAX_RAYS, NONE, "N", NULL,          \
     "rays of the start-up build that compiles every kernel and commits the "  \
     "buffers a batch this large needs (0: only a 64-ray build)")             \
  XX(warm_cache, FLAG, 0, 0, 0, NONE, "", "off",                               \
     "compile the kernels into $POCL_CACHE_DIR and exit")
/* clang-format on */

/* Limits of the contract that Info reports after the settings. */
/* clang-format off */
#define RT_FIXED_LIMITS_MAP(XX)                                                \
  XX(max_meta_bytes, RT_MAX_META_BYTES)                                        \
  XX(max_meta_fields, RT_MAX_META_FIELDS)                                      \
  XX(max_leaf_size, RT_MAX_LEAF_SIZE)                                          \
  XX(max_depth, RT_MAX_DEPTH)
/* clang-format on */

#define RT_SETTING_TYPE_STR const char *
#define RT_SETTING_TYPE_OCTAL unsigned
#define RT_SETTING_TYPE_U32 uint32_t
#define RT_SETTING_TYPE_U64 uint64_t
#define RT_SETTING_TYPE_SEC double
#define RT_SETTING_TYPE_LEVEL int
#define RT_SETTING_TYPE_FLAG int

/* One daemon's settings; every field is the flag of the same name. */
typedef struct {
#define XX(name, kind, ...) RT_SETTING_TYPE_##kind name;
  RT_SETTINGS_MAP(XX)
#undef XX
} rt_config_t;

/* The number of limits Info reports: the settings marked for it, then the
 * fixed ones. */
enum {
#define XX(name, kind, def, lo, hi, info, ...) +RT_SETTING_IN_INFO_##info
#define RT_SETTING_IN_INFO_NONE 0
#define RT_SETTING_IN_INFO_VALUE 1
#define RT_SETTING_IN_INFO_MS 1
#define YY(name, value) +1
  RT_INFO_LIMITS = 0 RT_SETTINGS_MAP(XX) RT_FIXED_LIMITS_MAP(YY)
#undef XX
#undef YY
};

/* Every setting at its default (derived ones still 0). */
void rt_config_default(rt_config_t *c);

/* Applies the derived defaults: max_frame_bytes from max_rays, a
 * --max-buffered-bytes that holds at least one largest frame, and
 * max_build_bytes from the machine's memory. */
void rt_config_derive(rt_config_t *c);

/* What the command line asks for. */
typedef enum {
  RT_CONFIG_RUN,       /* serve (or warm the cache) with *c */
  RT_CONFIG_EXIT_OK,   /* --help or --version printed: exit 0 */
  RT_CONFIG_EXIT_USAGE /* a bad flag or value, said on stderr: exit 2 */
} rt_config_action_t;

/* Parses argv into c (defaults first, derived defaults after). Prints the
 * usage for --help, "raytreed VERSION" for --version, and a message naming
 * the flag for anything wrong. argv's strings must outlive c. */
rt_config_action_t rt_config_parse(rt_config_t *c, int argc, char **argv);

/* Writes the usage text with every setting's default to f. */
void rt_config_usage(FILE *f);

/* Fills out (RT_INFO_LIMITS entries) with the limits Info reports, in
 * the order of the list. */
void rt_config_info_limits(const rt_config_t *c, rt_proto_named_t *out);

#endif
