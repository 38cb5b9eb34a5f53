/* The tests' engine fixture, apart from rays.c so that clients (the load
 * harness) can use the ray generators without linking OpenCL. */
#include <stdio.h>
#include <stdlib.h>

#include "engine.h"
#include "rays.h"

rt_engine_t *rt_test_engine_open(void) {
  rt_error_t err;
  rt_engine_config_t cfg = {getenv("RAYTREE_DEVICE"), NULL, 0};
  rt_engine_t *e = rt_engine_open(&cfg, &err);
  if (e == NULL)
    fprintf(stderr, "cannot open the engine: %s: %s\n", rt_code_name(err.code),
            err.msg);
  return e;
}
