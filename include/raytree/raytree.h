/* Everything a renderer needs from raytree: the version, error codes, the
 * batch, options and tree types, and the client of raytreed. Link with
 * `pkg-config --libs raytree`. */
#ifndef RAYTREE_RAYTREE_H
#define RAYTREE_RAYTREE_H

#include "client.h"
#include "error.h"
#include "tree.h"
#include "version.h"

#endif
