#include "stats.h"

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
}
