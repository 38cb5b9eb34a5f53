/* The programs' flag parser, usage text and connection flags, all from
 * each program's table of rt_flag_t rows (flags.h). */
#include "client/tools/flags.h"

#include <ctype.h>
#include <errno.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>

#include "proto/util.h"
#include "raytree/version.h"

enum { GIVEN_SOCKET = 1, GIVEN_TCP = 2 };

static void store_uint(void *dest, size_t size, uint64_t v) {
  uint8_t b8 = (uint8_t)v;
  uint16_t b16 = (uint16_t)v;
  uint32_t b32 = (uint32_t)v;
  memcpy(dest,
         size == 1   ? (void *)&b8
         : size == 2 ? (void *)&b16
         : size == 4 ? (void *)&b32
                     : (void *)&v,
         size);
}

static uint64_t load_uint(const void *src, size_t size) {
  uint8_t b8;
  uint16_t b16;
  uint32_t b32;
  uint64_t b64;
  switch (size) {
  case 1:
    return memcpy(&b8, src, 1), b8;
  case 2:
    return memcpy(&b16, src, 2), b16;
  case 4:
    return memcpy(&b32, src, 4), b32;
  default:
    return memcpy(&b64, src, 8), b64;
  }
}

/* A decimal whole number in [lo, hi] and nothing else: no sign, no space,
 * no suffix. */
static int parse_uint(const char *v, uint64_t lo, uint64_t hi, uint64_t *out) {
  char *end;
  if (!isdigit((unsigned char)v[0]))
    return -1;
  errno = 0;
  unsigned long long x = strtoull(v, &end, 10);
  if (*end != '\0' || errno || x < lo || x > hi)
    return -1;
  *out = x;
  return 0;
}

/* A number in [min, max] (NaN is in no range) and nothing after it. */
static int parse_real(const char *v, double min, double max, double *out) {
  char *end;
  if (v[0] == '\0' || isspace((unsigned char)v[0]))
    return -1;
  double x = strtod(v, &end);
  if (*end != '\0' || !(x >= min && x <= max))
    return -1;
  *out = x;
  return 0;
}

static int name_index(const char *const *names, const char *v, size_t len) {
  for (int i = 0; names[i]; i++)
    if (strlen(names[i]) == len && strncmp(names[i], v, len) == 0)
      return i;
  return -1;
}

/* "a, b or c" */
static void join_names(const char *const *names, const char *last_sep,
                       char *buf, size_t len) {
  size_t at = 0;
  buf[0] = '\0';
  for (int i = 0; names[i] && at < len; i++)
    at += (size_t)snprintf(buf + at, len - at, "%s%s",
                           i == 0         ? ""
                           : names[i + 1] ? ", "
                                          : last_sep,
                           names[i]);
}

/* What a row takes, for messages: "a number in 1 .. 4096". */
static void what_it_takes(const rt_flag_t *r, char *buf, size_t len) {
  char names[256];
  switch (r->kind) {
  case RT_FLAG_KIND_UINT:
    snprintf(buf, len, "a number in %llu .. %llu", (unsigned long long)r->lo,
             (unsigned long long)r->hi);
    return;
  case RT_FLAG_KIND_SECONDS:
  case RT_FLAG_KIND_REAL:
    snprintf(buf, len, "%s in %g .. %g",
             r->kind == RT_FLAG_KIND_SECONDS ? "seconds" : "a number", r->min,
             r->max);
    return;
  case RT_FLAG_KIND_CHOICE:
    join_names(r->names, " or ", names, sizeof(names));
    snprintf(buf, len, "%s", names);
    return;
  case RT_FLAG_KIND_SET:
    join_names(r->names, ", ", names, sizeof(names));
    snprintf(buf, len, "a comma list of %s, or none", names);
    return;
  default:
    snprintf(buf, len, "%s", r->metavar ? r->metavar : "a value");
  }
}

/* A comma list of names into a bit set; -1 on a name not in the list. */
static int parse_set(const char *const *names, const char *v, uint64_t *out) {
  uint64_t bits = 0;
  if (strcmp(v, "none") == 0) {
    *out = 0;
    return 0;
  }
  for (const char *p = v;; p++) {
    size_t n = strcspn(p, ",");
    int i = name_index(names, p, n);
    if (i < 0)
      return -1;
    bits |= 1ull << i;
    p += n;
    if (*p == '\0')
      break;
  }
  *out = bits;
  return 0;
}

/* Stores v into r's destination; -1 when v is not what r takes. */
static int store(const rt_flag_t *r, const char *v) {
  rt_flags_conn_t *conn = r->dest;
  uint64_t x;
  double d;
  int i;
  switch (r->kind) {
  case RT_FLAG_KIND_STRING:
    *(const char **)r->dest = v;
    return 0;
  case RT_FLAG_KIND_SOCKET:
    conn->socket = v;
    conn->given |= GIVEN_SOCKET;
    return 0;
  case RT_FLAG_KIND_TCP:
    if (rt_parse_hostport(v, "127.0.0.1", conn->host, sizeof(conn->host),
                          &conn->port) < 0)
      return -1;
    conn->given |= GIVEN_TCP;
    return 0;
  case RT_FLAG_KIND_UINT:
    if (parse_uint(v, r->lo, r->hi, &x) < 0)
      return -1;
    store_uint(r->dest, r->size, x);
    return 0;
  case RT_FLAG_KIND_SECONDS:
  case RT_FLAG_KIND_REAL:
    if (parse_real(v, r->min, r->max, &d) < 0)
      return -1;
    *(double *)r->dest = d;
    return 0;
  case RT_FLAG_KIND_SWITCH:
    store_uint(r->dest, r->size, 1);
    return 0;
  case RT_FLAG_KIND_CHOICE:
    if ((i = name_index(r->names, v, strlen(v))) < 0)
      return -1;
    store_uint(r->dest, r->size, (uint64_t)i);
    return 0;
  case RT_FLAG_KIND_SET:
    if (parse_set(r->names, v, &x) < 0)
      return -1;
    store_uint(r->dest, r->size, x);
    return 0;
  }
  return -1;
}

/* The default of r (its destination's value) as --help shows it; 0 when
 * it has none to show. */
static int shown_default(const rt_flag_t *r, char *buf, size_t len) {
  uint64_t x = r->size && r->kind != RT_FLAG_KIND_SOCKET &&
                       r->kind != RT_FLAG_KIND_TCP &&
                       r->kind != RT_FLAG_KIND_STRING
                   ? load_uint(r->dest, r->size)
                   : 0;
  double d = 0;
  switch (r->kind) {
  case RT_FLAG_KIND_STRING:
    return *(const char **)r->dest &&
           snprintf(buf, len, "%s", *(const char **)r->dest) >= 0;
  case RT_FLAG_KIND_SOCKET:
    return snprintf(buf, len, "%s", ((rt_flags_conn_t *)r->dest)->socket) >= 0;
  case RT_FLAG_KIND_UINT:
    return x >= r->lo && x <= r->hi &&
           snprintf(buf, len, "%llu", (unsigned long long)x) >= 0;
  case RT_FLAG_KIND_SECONDS:
  case RT_FLAG_KIND_REAL:
    d = *(const double *)r->dest;
    return d >= r->min && d <= r->max && snprintf(buf, len, "%g", d) >= 0;
  case RT_FLAG_KIND_CHOICE:
    for (uint64_t i = 0; r->names[i]; i++)
      if (i == x)
        return snprintf(buf, len, "%s", r->names[i]) >= 0;
    return 0;
  case RT_FLAG_KIND_SET:
    buf[0] = '\0';
    for (size_t i = 0, at = 0; r->names[i] && at < len; i++)
      if (x >> i & 1)
        at += (size_t)snprintf(buf + at, len - at, "%s%s", at ? "," : "",
                               r->names[i]);
    if (buf[0] == '\0')
      snprintf(buf, len, "none");
    return 1;
  default:
    return 0;
  }
}

enum { HELP_COLUMN = 26, HELP_WIDTH = 79, KEEP = '\x01' };

/* Writes text from column HELP_COLUMN, its words wrapped at HELP_WIDTH. */
static void write_wrapped(FILE *f, const char *text, int at) {
  for (const char *p = text; *p;) {
    size_t n = strcspn(p, " ");
    if (at > HELP_COLUMN && at + 1 + (int)n > HELP_WIDTH)
      at = fprintf(f, "\n%*s", HELP_COLUMN, "") - 1;
    else if (at > HELP_COLUMN)
      at += fprintf(f, " ");
    for (size_t i = 0; i < n; i++, at++) /* KEEP: a space kept in a word */
      fputc(p[i] == KEEP ? ' ' : p[i], f);
    p += n;
    p += strspn(p, " ");
  }
  fprintf(f, "\n");
}

/* One row of the usage: "  --rays N", its help and its default. */
static void write_row(FILE *f, const char *left, const char *help,
                      const char *def) {
  char text[1024];
  int at = fprintf(f, "  %-*s", HELP_COLUMN - 3, left);
  if (at >= HELP_COLUMN)
    at = fprintf(f, "\n%*s", HELP_COLUMN - 1, "") - 1;
  /* "[default: X]" is one word, never broken. */
  snprintf(text, sizeof(text), "%s%s%s%s", help, def ? " [default:\x01" : "",
           def ? def : "", def ? "]" : "");
  at += fprintf(f, " ");
  write_wrapped(f, text, at);
}

void rt_flags_usage(const rt_flags_spec_t *spec, FILE *f) {
  fprintf(f, "usage: %s%s%s [OPTION]...\n", spec->prog,
          spec->operand ? " " : "", spec->operand ? spec->operand : "");
  if (spec->about)
    fprintf(f, "%s\n", spec->about);
  fprintf(f, "Options:\n");
  for (size_t i = 0; i < spec->n_flags; i++) {
    const rt_flag_t *r = &spec->flags[i];
    char left[96], def[300];
    snprintf(left, sizeof(left), "%s%s%s", r->name, r->metavar ? " " : "",
             r->metavar ? r->metavar : "");
    write_row(f, left, r->help,
              shown_default(r, def, sizeof(def)) ? def : NULL);
  }
  write_row(f, "--help, -h", "print this and exit", NULL);
  write_row(f, "--version", "print the version and exit", NULL);
  if (spec->epilog)
    fprintf(f, "%s\n", spec->epilog);
}

int rt_flags_fail(const rt_flags_spec_t *spec, const char *fmt, ...) {
  va_list ap;
  fprintf(stderr, "%s: ", spec->prog);
  va_start(ap, fmt);
  vfprintf(stderr, fmt, ap);
  va_end(ap);
  fprintf(stderr, " (see %s --help)\n", spec->prog);
  return RT_FLAGS_EXIT_USAGE;
}

/* The row whose name is a up to any '='; NULL when none is. */
static const rt_flag_t *find_row(const rt_flags_spec_t *spec, const char *a) {
  size_t n = strcspn(a, "=");
  for (size_t i = 0; i < spec->n_flags; i++)
    if (strlen(spec->flags[i].name) == n &&
        strncmp(spec->flags[i].name, a, n) == 0)
      return &spec->flags[i];
  return NULL;
}

/* One flag at argv[*i] (its value at argv[*i + 1] unless "=VALUE");
 * RT_FLAGS_RUN, or the exit status after saying why. */
static int parse_flag(const rt_flags_spec_t *spec, int argc, char **argv,
                      int *i) {
  const char *a = argv[*i], *eq = strchr(a, '=');
  const rt_flag_t *r = find_row(spec, a);
  char what[320];
  if (r == NULL)
    return rt_flags_fail(spec, "unknown option '%s'", a);
  what_it_takes(r, what, sizeof(what));
  if (r->kind == RT_FLAG_KIND_SWITCH) {
    if (eq)
      return rt_flags_fail(spec, "%s takes no value", r->name);
    store(r, "");
    return RT_FLAGS_RUN;
  }
  const char *v = eq ? eq + 1 : *i + 1 < argc ? argv[++*i] : NULL;
  if (v == NULL)
    return rt_flags_fail(spec, "%s needs a value: %s", r->name, what);
  if (store(r, v) < 0)
    return rt_flags_fail(spec, "%s takes %s, got '%s'", r->name, what, v);
  return RT_FLAGS_RUN;
}

/* Checks across the connection rows: --socket or --tcp, not both. */
static int check_conn(const rt_flags_spec_t *spec) {
  for (size_t i = 0; i < spec->n_flags; i++) {
    const rt_flag_t *r = &spec->flags[i];
    if (r->kind == RT_FLAG_KIND_SOCKET &&
        (((const rt_flags_conn_t *)r->dest)->given & GIVEN_SOCKET) &&
        (((const rt_flags_conn_t *)r->dest)->given & GIVEN_TCP))
      return rt_flags_fail(spec, "give --socket or --tcp, not both");
  }
  return RT_FLAGS_RUN;
}

int rt_flags_parse(const rt_flags_spec_t *spec, int argc, char **argv) {
  int operands = 0;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i];
    if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
      rt_flags_usage(spec, stdout);
      return RT_FLAGS_EXIT_OK;
    }
    if (!strcmp(a, "--version")) {
      printf("%s %s\n", spec->prog, RT_VERSION);
      return RT_FLAGS_EXIT_OK;
    }
    if (a[0] != '-' || a[1] == '\0') {
      if (spec->operand == NULL || operands++ > 0)
        return rt_flags_fail(spec, "unexpected argument '%s'", a);
      *spec->operand_dest = a;
      continue;
    }
    int rc = parse_flag(spec, argc, argv, &i);
    if (rc != RT_FLAGS_RUN)
      return rc;
  }
  if (spec->operand && operands == 0)
    return rt_flags_fail(spec, "%s is required", spec->operand);
  return check_conn(spec);
}

int rt_flags_timeout_ms(const rt_flags_conn_t *c) {
  int ms = (int)(c->timeout_s * 1e3 + 0.5);
  return ms > 0 ? ms : 1;
}

int rt_flags_is_tcp(const rt_flags_conn_t *c) {
  return c->port >= 0;
}

int rt_flags_check_shm(const rt_flags_spec_t *spec, int shm,
                       const rt_flags_conn_t *c) {
  if (shm && rt_flags_is_tcp(c))
    return rt_flags_fail(spec, "--shm needs the Unix socket (--socket): "
                               "descriptors cannot travel over TCP");
  return RT_FLAGS_RUN;
}

rt_client_t *rt_flags_connect(const rt_flags_conn_t *c, rt_error_t *err) {
  int ms = rt_flags_timeout_ms(c);
  return rt_flags_is_tcp(c)
             ? rt_client_connect_tcp_timeout(c->host, c->port, ms, err)
             : rt_client_connect_timeout(c->socket, ms, err);
}

const char *rt_flags_where(const rt_flags_conn_t *c, char *buf, size_t len) {
  if (rt_flags_is_tcp(c))
    snprintf(buf, len, strchr(c->host, ':') ? "[%s]:%d" : "%s:%d", c->host,
             c->port);
  else
    snprintf(buf, len, "%s", c->socket);
  return buf;
}
