/* The command-line flags of the installed programs, from one table a
 * program: each row is a flag's name, kind, destination, range and help.
 * The module parses argv into the destinations, prints --help (every flag
 * with its default) and --version, and refuses every unknown flag or bad
 * value with one line "PROG: ..." on stderr naming the flag and what to
 * give (exit status 2). The daemon's own table is server/daemon/settings.h.
 *
 * A flag's default is its destination's value when rt_flags_parse is
 * called (set by the program, or by rt_options_default), so --help shows
 * what the program will use. A value outside the flag's range (0 for a
 * count that starts at 1, NULL for a string) means "not given" and is not
 * shown; the help text says what happens then.
 *
 * Every program gets --help (and -h) and --version; a program that talks
 * to the daemon adds the connection rows, the same everywhere:
 * RT_FLAG_SOCKET, RT_FLAG_TCP and RT_FLAG_TIMEOUT, into an
 * rt_flags_conn_t, and connects with rt_flags_connect. */
#ifndef RT_FLAGS_H
#define RT_FLAGS_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "raytree/client.h"

typedef enum {
  RT_FLAG_KIND_STRING,  /* const char *: the argument itself */
  RT_FLAG_KIND_UINT,    /* a whole number in [lo, hi], decimal */
  RT_FLAG_KIND_SECONDS, /* double seconds in [min, max] */
  RT_FLAG_KIND_REAL,    /* a double in [min, max] */
  RT_FLAG_KIND_SWITCH,  /* no value: sets the destination to 1 */
  RT_FLAG_KIND_CHOICE,  /* one of names[]: stores its index */
  RT_FLAG_KIND_SET,     /* a comma list of names[] or "none": bit i a name */
  RT_FLAG_KIND_SOCKET,  /* the built-in --socket PATH */
  RT_FLAG_KIND_TCP      /* the built-in --tcp [HOST:]PORT */
} rt_flag_kind_t;

/* One flag. Fill rows with the RT_FLAG_* macros below. */
typedef struct {
  const char *name; /* "--rays" */
  rt_flag_kind_t kind;
  void *dest;
  size_t size;              /* of *dest for the integer kinds: 1, 2, 4, 8 */
  uint64_t lo, hi;          /* UINT */
  double min, max;          /* SECONDS, REAL */
  const char *const *names; /* CHOICE, SET: NULL-terminated */
  const char *metavar;      /* "N", "PATH"; NULL for a switch */
  const char *help;
} rt_flag_t;

#define RT_FLAG_STRING(flag, var, meta, text)                                  \
  {                                                                            \
    flag, RT_FLAG_KIND_STRING, &(var), sizeof(var), 0, 0, 0, 0, NULL, meta,    \
        text                                                                   \
  }
#define RT_FLAG_UINT(flag, var, lo, hi, meta, text)                            \
  {                                                                            \
    flag, RT_FLAG_KIND_UINT, &(var), sizeof(var), (lo), (hi), 0, 0, NULL,      \
        meta, text                                                             \
  }
#define RT_FLAG_SECONDS(flag, var, min, max, text)                             \
  {                                                                            \
    flag, RT_FLAG_KIND_SECONDS, &(var), sizeof(var), 0, 0, (min), (max), NULL, \
        "SECONDS", text                                                        \
  }
#define RT_FLAG_REAL(flag, var, min, max, meta, text)                          \
  {                                                                            \
    flag, RT_FLAG_KIND_REAL, &(var), sizeof(var), 0, 0, (min), (max), NULL,    \
        meta, text                                                             \
  }
#define RT_FLAG_SWITCH(flag, var, text)                                        \
  {                                                                            \
    flag, RT_FLAG_KIND_SWITCH, &(var), sizeof(var), 0, 0, 0, 0, NULL, NULL,    \
        text                                                                   \
  }
#define RT_FLAG_CHOICE(flag, var, choices, meta, text)                         \
  {                                                                            \
    flag, RT_FLAG_KIND_CHOICE, &(var), sizeof(var), 0, 0, 0, 0, choices, meta, \
        text                                                                   \
  }
#define RT_FLAG_SET(flag, var, choices, meta, text)                            \
  {                                                                            \
    flag, RT_FLAG_KIND_SET, &(var), sizeof(var), 0, 0, 0, 0, choices, meta,    \
        text                                                                   \
  }

/* Where a client program finds the daemon, and how long it waits. */
typedef struct {
  const char *socket; /* --socket; RT_DEFAULT_SOCKET unless given */
  char host[256];     /* --tcp: the host (127.0.0.1 unless named) */
  int port;           /* --tcp: the port; -1 when --tcp was not given */
  double timeout_s;   /* --timeout: of connecting and of each call */
  int given;          /* internal: which of --socket, --tcp were given */
} rt_flags_conn_t;

#define RT_FLAGS_CONN_DEFAULT                                                  \
  { RT_DEFAULT_SOCKET, "", -1, RT_CLIENT_TIMEOUT_MS / 1000.0, 0 }

/* The connection rows: give --socket or --tcp, not both. --timeout takes
 * 0.001 .. 86400 seconds (under 1 ms would round to 0 ms, which waits for
 * ever). */
#define RT_FLAG_SOCKET(conn)                                                   \
  {                                                                            \
    "--socket", RT_FLAG_KIND_SOCKET, (conn), sizeof(*(conn)), 0, 0, 0, 0,      \
        NULL, "PATH", "the daemon's Unix socket"                               \
  }
#define RT_FLAG_TCP(conn)                                                      \
  {                                                                            \
    "--tcp", RT_FLAG_KIND_TCP, (conn), sizeof(*(conn)), 0, 0, 0, 0, NULL,      \
        "[HOST:]PORT", "TCP instead (HOST defaults to 127.0.0.1)"              \
  }
#define RT_FLAG_TIMEOUT(conn, text)                                            \
  RT_FLAG_SECONDS("--timeout", (conn)->timeout_s, 1e-3, 86400, text)

/* A program's flags and what its --help says around them. */
typedef struct {
  const char *prog;    /* "raytree-load": messages and --version */
  const char *about;   /* what the program does, under the usage line */
  const char *epilog;  /* after the options (exit statuses), or NULL */
  const char *operand; /* the one positional argument's metavar, or NULL */
  const char **operand_dest; /* where it goes; required when operand is set */
  const rt_flag_t *flags;
  size_t n_flags;
} rt_flags_spec_t;

/* What rt_flags_parse asks the caller to do. */
enum {
  RT_FLAGS_RUN = -1,      /* go on with the destinations filled */
  RT_FLAGS_EXIT_OK = 0,   /* --help or --version printed: exit 0 */
  RT_FLAGS_EXIT_USAGE = 2 /* a bad flag or value, said on stderr: exit 2 */
};

/* Parses argv[1..argc) into the rows' destinations ("--flag VALUE" or
 * "--flag=VALUE"). Returns RT_FLAGS_RUN, or the exit status after printing
 * the usage, the version, or one line naming what was wrong. argv's
 * strings must outlive the destinations. */
int rt_flags_parse(const rt_flags_spec_t *spec, int argc, char **argv);

/* Writes the usage, every flag with its current value as its default. */
void rt_flags_usage(const rt_flags_spec_t *spec, FILE *f);

/* Prints "PROG: MESSAGE (see PROG --help)" on stderr and returns
 * RT_FLAGS_EXIT_USAGE: for checks across flags after parsing. */
int rt_flags_fail(const rt_flags_spec_t *spec, const char *fmt, ...)
    __attribute__((format(printf, 2, 3)));

/* The connection's timeout in milliseconds (at least 1). */
int rt_flags_timeout_ms(const rt_flags_conn_t *c);

/* Is the daemon reached over TCP (--tcp given)? */
int rt_flags_is_tcp(const rt_flags_conn_t *c);

/* RT_FLAGS_RUN, or the refusal (exit status 2) of --shm over --tcp:
 * shared memory needs the Unix socket. */
int rt_flags_check_shm(const rt_flags_spec_t *spec, int shm,
                       const rt_flags_conn_t *c);

/* Connects as the flags say, with their timeout; NULL with err. */
rt_client_t *rt_flags_connect(const rt_flags_conn_t *c, rt_error_t *err);

/* "the socket PATH" or "HOST:PORT", for messages. */
const char *rt_flags_where(const rt_flags_conn_t *c, char *buf, size_t len);

#endif
