/* raytree error codes: one X-macro table for the enum, the wire names and the
 * default messages (the pattern of libuv's UV_ERRNO_MAP). */
#ifndef RAYTREE_ERROR_H
#define RAYTREE_ERROR_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* The one table of codes: XX(enum suffix, wire name, default message)
 * for each, then YY(enum suffix, counter): the name in raytreed's Stats
 * that counts Error answers of the code (none: the daemon never answers
 * it). Use RT_ERROR_MAP(XX) for the first part alone. */
/* clang-format off */
#define RT_ERROR_TABLE(XX, YY)                                                 \
  XX(OK, "OK", "success") YY(OK, none)                                         \
  XX(INVALID_RAY, "INVALID_RAY", "the batch holds invalid rays")               \
  YY(INVALID_RAY, error_invalid_ray)                                           \
  XX(INVALID_ARGUMENT, "INVALID_ARGUMENT", "an option is out of range")        \
  YY(INVALID_ARGUMENT, error_invalid_argument)                                 \
  XX(TOO_LARGE, "TOO_LARGE", "the batch is larger than a limit")               \
  YY(TOO_LARGE, error_too_large)                                               \
  XX(BUSY, "BUSY", "the device queue is full") YY(BUSY, error_busy)            \
  XX(DEVICE_ERROR, "DEVICE_ERROR", "the OpenCL device failed")                 \
  YY(DEVICE_ERROR, error_device)                                               \
  XX(NO_DEVICE, "NO_DEVICE", "no usable OpenCL device")                        \
  YY(NO_DEVICE, error_device)                                                  \
  XX(OUT_OF_MEMORY, "OUT_OF_MEMORY", "host memory is exhausted")               \
  YY(OUT_OF_MEMORY, error_out_of_memory)                                       \
  XX(SHUTTING_DOWN, "SHUTTING_DOWN", "the daemon is shutting down")            \
  YY(SHUTTING_DOWN, error_shutting_down)                                       \
  XX(IO, "IO", "a file could not be read") YY(IO, none)                        \
  XX(PROTOCOL, "PROTOCOL", "the frame or message is malformed")                \
  YY(PROTOCOL, error_protocol)
/* clang-format on */

/* XX(enum suffix, wire name, default message) */
#define RT_ERROR_NO_COUNTER_(code, counter)
/* clang-format off */
#define RT_ERROR_MAP(XX) RT_ERROR_TABLE(XX, RT_ERROR_NO_COUNTER_)
/* clang-format on */

typedef enum {
#define XX(name, wire, msg) RT_E##name,
  RT_ERROR_MAP(XX)
#undef XX
      RT_E_COUNT
} rt_code_t;

/* An error a person will read: the code and a message that says what to
 * change ("leaf_size must be >= 1, got 0"). */
typedef struct {
  rt_code_t code; /* RT_EOK when nothing failed */
  char msg[512];  /* NUL-terminated, empty when code is RT_EOK */
} rt_error_t;

/* The wire name of a code ("INVALID_RAY"); a static string. */
const char *rt_code_name(rt_code_t code);

/* The code of a wire name ("BUSY"), or RT_E_COUNT when unknown. */
rt_code_t rt_code_from_name(const char *name);

/* Fills err (which may be NULL) with code and a printf-style message and
 * returns code, so callers can write `return rt_set_error(err, ...)`. */
rt_code_t rt_set_error(rt_error_t *err, rt_code_t code, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));

/* Resets err to RT_EOK. */
void rt_clear_error(rt_error_t *err);

#ifdef __cplusplus
}
#endif

#endif
