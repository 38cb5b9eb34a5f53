/* The PNG writer of png.h: one IDAT chunk, no filter. */
#include "client/examples/common/png.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <zlib.h>

static void put32(uint8_t *p, uint32_t v) {
  p[0] = (uint8_t)(v >> 24), p[1] = (uint8_t)(v >> 16);
  p[2] = (uint8_t)(v >> 8), p[3] = (uint8_t)v;
}

static void chunk(FILE *f, const char *type, const uint8_t *data,
                  uint32_t len) {
  uint8_t b[8];
  put32(b, len);
  memcpy(b + 4, type, 4);
  fwrite(b, 1, 8, f);
  if (len)
    fwrite(data, 1, len, f);
  uint32_t crc = (uint32_t)crc32(0, (const Bytef *)type, 4);
  crc = (uint32_t)crc32(crc, data, len);
  put32(b, crc);
  fwrite(b, 1, 4, f);
}

int demo_write_png(const char *path, const uint8_t *pixels, int w, int h,
                   int channels) {
  size_t line = (size_t)channels * (size_t)w;
  size_t row = line + 1, raw_len = row * (size_t)h;
  uint8_t *raw = malloc(raw_len);
  uLongf zlen = compressBound(raw_len);
  uint8_t *z = malloc(zlen);
  FILE *f = raw && z ? fopen(path, "wb") : NULL;
  if (f == NULL) {
    free(raw), free(z);
    return -1;
  }
  for (int y = 0; y < h; y++) {
    raw[(size_t)y * row] = 0; /* filter type: none */
    memcpy(raw + (size_t)y * row + 1, pixels + (size_t)y * line, line);
  }
  compress2(z, &zlen, raw, raw_len, 6);
  uint8_t ihdr[13];
  put32(ihdr, (uint32_t)w);
  put32(ihdr + 4, (uint32_t)h);
  ihdr[8] = 8;                     /* bits a channel */
  ihdr[9] = channels == 3 ? 2 : 0; /* colour type: RGB or grey */
  ihdr[10] = ihdr[11] = ihdr[12] = 0;
  fwrite("\x89PNG\r\n\x1a\n", 1, 8, f);
  chunk(f, "IHDR", ihdr, 13);
  chunk(f, "IDAT", z, (uint32_t)zlen);
  chunk(f, "IEND", NULL, 0);
  free(raw), free(z);
  return fclose(f) == 0 ? 0 : -1;
}
