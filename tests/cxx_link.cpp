// The installed headers from C++: every public header compiles, and the
// client library links (tests/test_install.sh builds this through
// raytree.pc). Connecting to a socket that is not there must fail cleanly.
#include <raytree/raytree.h>

#include <cstdio>
#include <cstring>

int main() {
  rt_error_t err;
  rt_client_t *c = rt_client_connect("/nonexistent/raytree.sock", &err);
  if (c != nullptr || err.code != RT_EIO) {
    std::fprintf(stderr, "expected an IO error\n");
    return 1;
  }
  rt_options_t opt;
  rt_options_default(&opt);
  if (rt_options_check(&opt, &err) != RT_EOK || opt.leaf_size != 64)
    return 1;
  std::printf("raytree %s from C++: %s\n", RT_VERSION, rt_code_name(RT_EBUSY));
  return std::strcmp(rt_code_name(RT_EBUSY), "BUSY") != 0;
}
