/* The path tracer's physics, apart from tracing: camera rays, diffuse
 * shading with a sky or an emitter, Russian roulette, and the image. Each
 * random number is a hash of (path, bounce, dimension), and a path is
 * pixel * spp + sample, so no order of tracing or shading can change a
 * ray or a pixel. */
#ifndef PT_WAVEFRONT_H
#define PT_WAVEFRONT_H

#include <stddef.h>
#include <stdint.h>

#include "client/examples/pt/scene.h"
#include "client/examples/pt/trace.h"

/* The state of every path of a pass, indexed by path. */
typedef struct {
  size_t n_paths;    /* width * height * spp */
  float *throughput; /* 3 floats a path: what the next hit's light is worth */
  float *radiance;   /* 3 floats a path: light gathered so far */
} pt_paths_t;

/* Allocates paths for w * h * spp paths, radiance zero. */
void pt_paths_init(pt_paths_t *p, int w, int h, int spp);
void pt_paths_free(pt_paths_t *p);

/* Bounce 0: one camera ray a pixel and sample into out (replaced), in
 * pixel x sample order; throughputs set to one. */
void pt_camera_rays(const pt_scene_t *sc, int w, int h, int spp, pt_paths_t *p,
                    pt_stream_t *out);

/* Light tracing's bounce 0 (--light): one photon a path, in path order
 * (emission order), from the room's ceiling light or an area light above
 * the terrain, cosine-weighted about the light's downward normal;
 * throughputs set to one. Later bounces shade as a camera path's do. */
void pt_light_rays(const pt_scene_t *sc, pt_paths_t *p, pt_stream_t *out);

/* Shades the hits of the rays of bounce `bounce` of in, in stream order:
 * light from the sky or an emitter joins the path's radiance; a path hit
 * on a diffuse surface continues, unless this was the last bounce
 * (`bounces`) or Russian roulette (from bounce 2) ends it. The next
 * bounce's rays go to out (replaced; it may be in) in the same order,
 * dead paths compacted out. */
void pt_shade(const pt_scene_t *sc, const pt_stream_t *in, const pt_hit_t *hit,
              int bounce, int bounces, pt_paths_t *p, pt_stream_t *out);

/* The image of the paths: each pixel the mean of its spp paths (summed in
 * sample order), tone mapped to 8-bit sRGB-ish RGB into rgb (w * h * 3). */
void pt_image(const pt_paths_t *p, int w, int h, int spp, uint8_t *rgb);

#endif
