/* A fake daemon for the C client's tests: a Unix socket in a fresh
 * temporary directory and a thread that serves its first connection with
 * a function of the test's (it plays raytreed, honest or hostile). */
#ifndef RT_TEST_FAKE_H
#define RT_TEST_FAKE_H

#include <pthread.h>

#include "raytree/client.h"

typedef void (*rt_serve_fn)(int fd);

typedef struct {
  char dir[40], path[80]; /* the directory and its socket */
  int listen_fd;
  rt_serve_fn serve; /* serves the first connection, then it closes */
  pthread_t thread;
} rt_fake_t;

/* Listens and starts the thread; fails the test when it cannot. */
void rt_fake_start(rt_fake_t *f, rt_serve_fn serve);

/* A C client connected to f with a timeout of timeout_ms. */
rt_client_t *rt_fake_connect(rt_fake_t *f, int timeout_ms);

/* Joins the thread (its serve function returned) and removes the
 * socket and directory. */
void rt_fake_stop(rt_fake_t *f);

#endif
