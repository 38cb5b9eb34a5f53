#include "raytree/error.h"

#include <stdarg.h>
#include <stdio.h>
#include <string.h>

const char *rt_code_name(rt_code_t code) {
  switch (code) {
#define XX(name, wire, msg)                                                    \
  case RT_E##name:                                                             \
    return wire;
    RT_ERROR_MAP(XX)
#undef XX
  default:
    return "UNKNOWN";
  }
}

rt_code_t rt_code_from_name(const char *name) {
#define XX(code, wire, msg)                                                    \
  if (!strcmp(name, wire))                                                     \
    return RT_E##code;
  RT_ERROR_MAP(XX)
#undef XX
  return RT_E_COUNT;
}

rt_code_t rt_set_error(rt_error_t *err, rt_code_t code, const char *fmt, ...) {
  if (err == NULL)
    return code;
  err->code = code;
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(err->msg, sizeof(err->msg), fmt, ap);
  va_end(ap);
  return code;
}

void rt_clear_error(rt_error_t *err) {
  if (err == NULL)
    return;
  err->code = RT_EOK;
  err->msg[0] = '\0';
}
