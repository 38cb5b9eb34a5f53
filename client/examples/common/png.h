/* An 8-bit PNG writer on zlib, enough for the demos' images: grey
 * (raytree-ao) or RGB (raytree-pt). */
#ifndef DEMO_PNG_H
#define DEMO_PNG_H

#include <stdint.h>

/* Writes w x h pixels of `channels` bytes each (1: grey, 3: RGB), rows
 * top to bottom, to path. Returns 0, or -1 when the file cannot be
 * written. */
int demo_write_png(const char *path, const uint8_t *pixels, int w, int h,
                   int channels);

#endif
