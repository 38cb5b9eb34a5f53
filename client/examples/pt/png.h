/* An 8-bit RGB PNG writer on zlib, enough for raytree-pt's image. */
#ifndef PT_PNG_H
#define PT_PNG_H

#include <stdint.h>

/* Writes w x h pixels of 3 bytes each, rows top to bottom, to path.
 * Returns 0, or -1 when the file cannot be written. */
int pt_write_png(const char *path, const uint8_t *rgb, int w, int h);

#endif
