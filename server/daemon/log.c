#include "server/daemon/log.h"

#include <stdarg.h>
#include <stdio.h>
#include <string.h>

int rt_log_level = RT_LOG_INFO;

static const char *const names[] = {"error", "warn", "info", "debug"};

int rt_log_parse(const char *s) {
  for (int i = 0; i < 4; i++)
    if (s && !strcmp(s, names[i]))
      return i;
  return -1;
}

void rt_log(rt_log_level_t level, const char *fmt, ...) {
  if ((int)level > rt_log_level)
    return;
  char line[1024];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(line, sizeof(line), fmt, ap);
  va_end(ap);
  fprintf(stderr, "raytreed: %s: %s\n", names[level], line);
}
