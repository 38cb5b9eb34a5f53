/* The flag parser, usage text, defaults and Info limits, all generated
 * from RT_SETTINGS_MAP (settings.h). */
#include "server/daemon/settings.h"

#include <errno.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "raytree/version.h"

typedef enum {
  KIND_STR,
  KIND_OCTAL,
  KIND_U32,
  KIND_U64,
  KIND_SEC,
  KIND_LEVEL,
  KIND_FLAG
} kind_t;

typedef struct {
  const char *name; /* the field; the flag is --name with '-' for '_' */
  kind_t kind;
  size_t offset; /* of the field in rt_config_t */
  uint64_t lo, hi;
  const char *metavar, *shown, *help;
} setting_t;

static const setting_t settings[] = {
#define XX(name, kind, def, lo, hi, info, metavar, shown, help)                \
  {#name,                                                                      \
   KIND_##kind,                                                                \
   offsetof(rt_config_t, name),                                                \
   (uint64_t)(lo),                                                             \
   (uint64_t)(hi),                                                             \
   metavar,                                                                    \
   shown,                                                                      \
   help},
    RT_SETTINGS_MAP(XX)
#undef XX
};
enum { N_SETTINGS = sizeof(settings) / sizeof(*settings) };

void rt_config_default(rt_config_t *c) {
  memset(c, 0, sizeof(*c));
#define XX(name, kind, def, ...) c->name = (RT_SETTING_TYPE_##kind)(def);
  RT_SETTINGS_MAP(XX)
#undef XX
}

void rt_config_derive(rt_config_t *c) {
  if (c->max_frame_bytes == 0)
    c->max_frame_bytes = RT_FRAME_BYTES_FOR(c->max_rays);
  /* One largest request must always fit the budget. */
  if (c->max_buffered_bytes < c->max_frame_bytes + 128)
    c->max_buffered_bytes = c->max_frame_bytes + 128;
  if (c->max_build_bytes == 0) {
    long pages = sysconf(_SC_PHYS_PAGES), page = sysconf(_SC_PAGESIZE);
    c->max_build_bytes = pages > 0 && page > 0
                             ? (uint64_t)pages * (uint64_t)page / 4 * 3
                             : UINT64_MAX;
  }
}

/* "--max-rays" for "max_rays". */
static void flag_of(const setting_t *s, char *buf, size_t len) {
  snprintf(buf, len, "--%s", s->name);
  for (char *p = buf + 2; *p; p++)
    if (*p == '_')
      *p = '-';
}

/* The default of s in c, as --help shows it. */
static void shown_default(const setting_t *s, const rt_config_t *c, char *buf,
                          size_t len) {
  const char *at = (const char *)c + s->offset;
  if (s->shown) {
    snprintf(buf, len, "%s", s->shown);
    return;
  }
  switch (s->kind) {
  case KIND_U32:
    snprintf(buf, len, "%u", *(const uint32_t *)at);
    break;
  case KIND_U64:
    snprintf(buf, len, "%llu", (unsigned long long)*(const uint64_t *)at);
    break;
  case KIND_SEC:
    snprintf(buf, len, "%g", *(const double *)at);
    break;
  default:
    snprintf(buf, len, "?");
  }
}

void rt_config_usage(FILE *f) {
  rt_config_t d;
  rt_config_default(&d);
  fprintf(f, "usage: raytreed --socket PATH [OPTION VALUE]...\n"
             "       raytreed --warm-cache [--device SPEC]\n"
             "       raytreed --help | --version\n"
             "Serves 5D ray trees (docs/PROTOCOL.md) until SIGTERM, SIGINT or "
             "SIGQUIT.\n"
             "Options, each with its default:\n");
  for (int i = 0; i < N_SETTINGS; i++) {
    char flag[64], left[96], def[64];
    flag_of(&settings[i], flag, sizeof(flag));
    snprintf(left, sizeof(left), "%s %s", flag, settings[i].metavar);
    shown_default(&settings[i], &d, def, sizeof(def));
    fprintf(f, "  %-32s %s [default: %s]\n", left, settings[i].help, def);
  }
  fprintf(f, "  %-32s %s\n  %-32s %s\n", "--help", "print this and exit",
          "--version", "print the version and exit");
}

/* Parses a whole number in [lo, hi]; -1 when v is not one. */
static int parse_number(const char *v, int base, uint64_t lo, uint64_t hi,
                        uint64_t *out) {
  char *end;
  errno = 0;
  unsigned long long x = strtoull(v, &end, base);
  if (*v == '\0' || *v == '-' || *end != '\0' || errno || x < lo || x > hi)
    return -1;
  *out = x;
  return 0;
}

/* Stores v into the field of s; -1 with a message when v does not fit. */
static int set_value(const setting_t *s, const char *flag, const char *v,
                     rt_config_t *c) {
  char *at = (char *)c + s->offset;
  uint64_t x = 0;
  double secs;
  char *end;
  switch (s->kind) {
  case KIND_STR:
    *(const char **)at = v;
    return 0;
  case KIND_OCTAL:
  case KIND_U32:
  case KIND_U64:
    if (parse_number(v, s->kind == KIND_OCTAL ? 8 : 10, s->lo, s->hi, &x)) {
      fprintf(stderr,
              "raytreed: %s takes a%s number in %llu .. %llu, "
              "got '%s'\n",
              flag, s->kind == KIND_OCTAL ? "n octal" : "",
              (unsigned long long)s->lo, (unsigned long long)s->hi, v);
      return -1;
    }
    if (s->kind == KIND_U64)
      *(uint64_t *)at = x;
    else
      *(unsigned *)at = (unsigned)x; /* uint32_t and unsigned alike */
    return 0;
  case KIND_SEC:
    secs = strtod(v, &end);
    if (*v == '\0' || *end != '\0' || !(secs > 0) || secs > 1e7) {
      fprintf(stderr, "raytreed: %s takes seconds > 0, got '%s'\n", flag, v);
      return -1;
    }
    *(double *)at = secs;
    return 0;
  case KIND_LEVEL:
    if (rt_log_parse(v) < 0) {
      fprintf(stderr,
              "raytreed: %s takes error, warn, info or debug, got "
              "'%s'\n",
              flag, v);
      return -1;
    }
    *(int *)at = rt_log_parse(v);
    return 0;
  case KIND_FLAG:
    *(int *)at = 1;
    return 0;
  }
  return -1;
}

/* The setting whose flag is a (before any '='), or NULL. */
static const setting_t *find_setting(const char *a, char *flag, size_t len) {
  size_t n = strcspn(a, "=");
  for (int i = 0; i < N_SETTINGS; i++) {
    flag_of(&settings[i], flag, len);
    if (strlen(flag) == n && strncmp(flag, a, n) == 0)
      return &settings[i];
  }
  return NULL;
}

rt_config_action_t rt_config_parse(rt_config_t *c, int argc, char **argv) {
  rt_config_default(c);
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i];
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      rt_config_usage(stdout);
      return RT_CONFIG_EXIT_OK;
    }
    if (!strcmp(a, "--version")) {
      printf("raytreed %s\n", RT_VERSION);
      return RT_CONFIG_EXIT_OK;
    }
    char flag[64];
    const setting_t *s = find_setting(a, flag, sizeof(flag));
    if (s == NULL) {
      fprintf(stderr, "raytreed: unknown option %s (see raytreed --help)\n", a);
      return RT_CONFIG_EXIT_USAGE;
    }
    const char *eq = strchr(a, '=');
    const char *v = eq ? eq + 1 : s->kind == KIND_FLAG ? "" : argv[++i];
    if (v == NULL) {
      fprintf(stderr, "raytreed: %s needs a value (see raytreed --help)\n",
              flag);
      return RT_CONFIG_EXIT_USAGE;
    }
    if (set_value(s, flag, v, c) < 0)
      return RT_CONFIG_EXIT_USAGE;
  }
  if (c->socket == NULL && !c->warm_cache) {
    fprintf(stderr, "raytreed: --socket PATH is required (see raytreed "
                    "--help)\n");
    return RT_CONFIG_EXIT_USAGE;
  }
  rt_config_derive(c);
  return RT_CONFIG_RUN;
}

void rt_config_info_limits(const rt_config_t *c, rt_proto_named_t *out) {
  size_t n = 0;
#define RT_INFO_NONE(name)
#define RT_INFO_VALUE(name) out[n++] = (rt_proto_named_t){#name, c->name};
#define RT_INFO_MS(name)                                                       \
  out[n++] = (rt_proto_named_t){#name "_ms", (uint64_t)(c->name * 1e3)};
#define XX(name, kind, def, lo, hi, info, ...) RT_INFO_##info(name)
#define YY(name, value) out[n++] = (rt_proto_named_t){#name, (value)};
  RT_SETTINGS_MAP(XX)
  RT_FIXED_LIMITS_MAP(YY)
#undef XX
#undef YY
#undef RT_INFO_NONE
#undef RT_INFO_VALUE
#undef RT_INFO_MS
}
