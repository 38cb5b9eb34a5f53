#include "server/daemon/stats.h"

#include "proto/util.h"

const char *rt_stat_name(rt_stat_id_t id) {
  static const char *const names[] = {
#define XX(name) #name,
      RT_COUNTER_MAP(XX)
#undef XX
  };
  return (unsigned)id < RT_STAT_COUNT ? names[id] : "unknown";
}

double rt_latency_bound_ms(int i) {
  return 0.25 * (double)(1u << i);
}

void rt_stats_latency(rt_stats_t *s, double ms) {
  int i = 0;
  while (i < RT_LATENCY_BUCKETS && ms > rt_latency_bound_ms(i))
    i++;
  s->latency[i]++;
  s->latency_sum_ms += ms;
}

void rt_stats_view(const rt_stats_t *s, rt_stats_view_t *v) {
  for (int i = 0; i < RT_STAT_COUNT; i++) {
    v->counters[i].name = rt_stat_name((rt_stat_id_t)i);
    v->counters[i].value = s->counter[i];
  }
  for (int i = 0; i < RT_LATENCY_BUCKETS; i++)
    v->bounds_ms[i] = rt_latency_bound_ms(i);
  v->msg.counters = v->counters;
  v->msg.n_counters = RT_STAT_COUNT;
  v->msg.latency_bounds_ms = v->bounds_ms;
  v->msg.latency_counts = s->latency;
  v->msg.latency_sum_ms = s->latency_sum_ms;
  v->msg.n_buckets = RT_LATENCY_BUCKETS;
}

double rt_stats_uptime_s(const rt_stats_t *s) {
  return rt_now_s() - s->started;
}
