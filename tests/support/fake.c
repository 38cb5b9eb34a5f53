/* A fake daemon for the C client's tests (fake.h). */
#include "tests/support/fake.h"

#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <unistd.h>

#include <cmocka.h>

static void *fake_main(void *arg) {
  rt_fake_t *f = arg;
  int fd = accept(f->listen_fd, NULL, NULL);
  if (fd >= 0) {
    f->serve(fd);
    close(fd);
  }
  return NULL;
}

void rt_fake_start(rt_fake_t *f, rt_serve_fn serve) {
  snprintf(f->dir, sizeof(f->dir), "/tmp/raytree-fake-XXXXXX");
  assert_non_null(mkdtemp(f->dir));
  snprintf(f->path, sizeof(f->path), "%s/fake.sock", f->dir);
  struct sockaddr_un sa = {0};
  sa.sun_family = AF_UNIX;
  snprintf(sa.sun_path, sizeof(sa.sun_path), "%s", f->path);
  f->listen_fd = socket(AF_UNIX, SOCK_STREAM, 0);
  assert_true(f->listen_fd >= 0);
  assert_int_equal(bind(f->listen_fd, (struct sockaddr *)&sa, sizeof(sa)), 0);
  assert_int_equal(listen(f->listen_fd, 4), 0);
  f->serve = serve;
  assert_int_equal(pthread_create(&f->thread, NULL, fake_main, f), 0);
}

rt_client_t *rt_fake_connect(rt_fake_t *f, int timeout_ms) {
  rt_error_t err;
  rt_client_t *c = rt_client_connect_timeout(f->path, timeout_ms, &err);
  if (c == NULL)
    fail_msg("connect: %s", err.msg);
  assert_int_equal(err.code, RT_EOK);
  return c;
}

void rt_fake_stop(rt_fake_t *f) {
  pthread_join(f->thread, NULL);
  close(f->listen_fd);
  unlink(f->path);
  rmdir(f->dir);
}
