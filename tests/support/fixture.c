/* The tests' engine fixture, apart from rays.c so that clients (the load
 * harness) can use the ray generators without linking OpenCL. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include <cmocka.h>

#include "server/engine/engine.h"
#include "tests/support/fixture.h"

rt_engine_t *rt_test_engine_open(void) {
  rt_error_t err;
  rt_engine_config_t cfg = {getenv("RAYTREE_DEVICE"), NULL, 0};
  rt_engine_t *e = rt_engine_open(&cfg, &err);
  if (e == NULL)
    fprintf(stderr, "cannot open the engine: %s: %s\n", rt_code_name(err.code),
            err.msg);
  return e;
}

/* RT_TEST=PATTERN runs only the tests of a program whose names match it
 * (cmocka's filter: * and ? as in a shell), e.g. RT_TEST=test_no_leaks
 * build/test_shm. Set before main runs, so no test program needs a line
 * of its own for it. */
__attribute__((constructor)) static void test_filter_from_env(void) {
  const char *pattern = getenv("RT_TEST");
  if (pattern != NULL && *pattern != '\0')
    cmocka_set_test_filter(pattern);
}
