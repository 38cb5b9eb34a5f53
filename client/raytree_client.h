/* The C client's header under the name SPEC section 10 promises; the header
 * itself is include/raytree/client.h (installed as <raytree/client.h>). */
#include "include/raytree/client.h"
