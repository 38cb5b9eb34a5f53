/* raytree-ping: exits 0 when the daemon answers a Ping within --timeout,
 * 1 otherwise (with why on stderr), 2 on bad flags. The container health
 * check. */
#include <stdio.h>

#include "client/tools/flags.h"
#include "raytree/client.h"

int main(int argc, char **argv) {
  rt_flags_conn_t conn = RT_FLAGS_CONN_DEFAULT;
  conn.timeout_s = 3; /* a health check answers fast or not at all */
  const rt_flag_t flags[] = {
      RT_FLAG_SOCKET(&conn),
      RT_FLAG_TCP(&conn),
      RT_FLAG_TIMEOUT(&conn, "give up after this long"),
  };
  const rt_flags_spec_t spec = {
      "raytree-ping",
      "Asks raytreed for a Ping.",
      "Exits 0 when raytreed answers, 1 when it does not, 2 on bad flags.",
      NULL,
      NULL,
      flags,
      sizeof(flags) / sizeof(*flags)};
  int rc = rt_flags_parse(&spec, argc, argv);
  if (rc != RT_FLAGS_RUN)
    return rc;
  rt_error_t err;
  rt_client_t *c = rt_flags_connect(&conn, &err);
  if (c == NULL || rt_client_ping(c, &err) != RT_EOK) {
    fprintf(stderr, "raytree-ping: %s: %s\n", rt_code_name(err.code), err.msg);
    rt_client_close(c);
    return 1;
  }
  rt_client_close(c);
  return 0;
}
