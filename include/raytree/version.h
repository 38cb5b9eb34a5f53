/* The version of raytree: the daemon reports it in Info, the Python package
 * and raytree.pc carry the same string (the Makefile reads it from here). */
#ifndef RAYTREE_VERSION_H
#define RAYTREE_VERSION_H

#define RT_VERSION_MAJOR 0
#define RT_VERSION_MINOR 1
#define RT_VERSION_PATCH 0
#define RT_VERSION "0.1.0"
/* One number that grows with every release: 0x00MMmmpp. */
#define RT_VERSION_HEX                                                         \
  ((RT_VERSION_MAJOR << 16) | (RT_VERSION_MINOR << 8) | RT_VERSION_PATCH)

#endif
