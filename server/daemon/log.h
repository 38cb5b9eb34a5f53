/* The daemon's log: lines on stderr, filtered by --log-level. */
#ifndef RT_LOG_H
#define RT_LOG_H

typedef enum {
  RT_LOG_ERROR = 0,
  RT_LOG_WARN = 1,
  RT_LOG_INFO = 2,
  RT_LOG_DEBUG = 3
} rt_log_level_t;

/* The level in force; RT_LOG_INFO unless --log-level says otherwise. */
extern int rt_log_level;

/* The level named s ("error", "warn", "info", "debug"), or -1. */
int rt_log_parse(const char *s);

/* One line "raytreed: LEVEL: message" when level is in force. */
void rt_log(rt_log_level_t level, const char *fmt, ...)
    __attribute__((format(printf, 2, 3)));

#endif
