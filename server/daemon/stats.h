/* The daemon's counters and latency histogram (the stats message). Only
 * the loop thread touches them. */
#ifndef RT_STATS_H
#define RT_STATS_H

#include <stdint.h>

#include "proto/codec.h"

/* XX(name): one counter each, reported under that name. */
/* clang-format off */
#define RT_COUNTER_MAP(XX)                                                     \
  XX(connections_accepted)                                                     \
  XX(connections_closed)                                                       \
  XX(requests) /* frames read whole */                                         \
  XX(builds)   /* build requests answered with a tree */                       \
  XX(rays)     /* rays in those builds */                                      \
  XX(errors)   /* error answers, all codes */                                  \
  XX(error_invalid_ray)                                                        \
  XX(error_invalid_argument)                                                   \
  XX(error_too_large)                                                          \
  XX(error_busy)                                                               \
  XX(error_device)                                                             \
  XX(error_protocol)                                                           \
  XX(error_shutting_down)                                                      \
  XX(limit_frame_bytes) /* frames refused by --max-frame-bytes */              \
  XX(limit_rays)        /* builds refused by --max-rays */                     \
  XX(limit_connections) /* connections refused by --max-connections */         \
  XX(limit_queue)       /* builds refused BUSY by --queue-depth */             \
  XX(limit_buffered)    /* frames refused BUSY by --max-buffered-bytes */      \
  XX(closed_idle)       /* connections closed by --idle-timeout */             \
  XX(closed_slow)       /* connections closed by --slow-timeout */             \
  XX(closed_protocol)   /* connections closed because framing was lost */      \
  XX(clients_gone)      /* answers dropped: the client left first */           \
  XX(read_paused)       /* times a connection hit a backpressure mark */       \
  XX(bytes_in)                                                                 \
  XX(bytes_out)                                                                \
  XX(error_out_of_memory)   /* Error frames OUT_OF_MEMORY */                 \
  XX(accept_failed)         /* connections refused for want of fds */        \
  XX(closed_frame_deadline) /* closed by --frame-timeout/--min-frame-rate */ \
  XX(limit_peer)            /* refused by --max-connections-per-uid/-ip */   \
  XX(limit_output)          /* requests refused BUSY by --max-output-bytes */\
  XX(limit_build_bytes)     /* builds refused for their memory estimate */   \
  XX(builds_cancelled)      /* queued builds dropped: their client left */ \
  XX(shm_answered_inline)   /* shared-memory builds whose tree did not   \
                               fit the output area: answered inline */   \
  XX(closed_stalled)        /* closed for reading none of their answers  \
                               while --max-output-bytes ran short */
/* clang-format on */

typedef enum {
#define XX(name) RT_STAT_##name,
  RT_COUNTER_MAP(XX)
#undef XX
      RT_STAT_COUNT
} rt_stat_id_t;

/* Latency buckets: upper bounds 0.25 ms * 2^i, and one overflow bucket. */
#define RT_LATENCY_BUCKETS 16

typedef struct {
  uint64_t counter[RT_STAT_COUNT];
  uint64_t latency[RT_LATENCY_BUCKETS + 1];
  double latency_sum_ms; /* of every latency counted, for a histogram's _sum */
  double started;        /* rt_now_s() at start */
} rt_stats_t;

/* Seconds since s->started. */
double rt_stats_uptime_s(const rt_stats_t *s);

/* The counter's name ("builds"); a static string. */
const char *rt_stat_name(rt_stat_id_t id);

/* The upper bound of latency bucket i, in milliseconds. */
double rt_latency_bound_ms(int i);

/* Counts one answered request of `ms` milliseconds. */
void rt_stats_latency(rt_stats_t *s, double ms);

/* Room for the Stats frame's view of s, filled by rt_stats_view. */
typedef struct {
  rt_proto_named_t counters[RT_STAT_COUNT];
  double bounds_ms[RT_LATENCY_BUCKETS];
  rt_proto_stats_t msg; /* points into the arrays above and into s */
} rt_stats_view_t;

/* Fills v from s; queue_depth, connections and uptime_s are the caller's. */
void rt_stats_view(const rt_stats_t *s, rt_stats_view_t *v);

#endif
