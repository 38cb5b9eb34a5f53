/* The scenes of raytree-pt: a triangle mesh with one material a triangle,
 * built into one Embree 3 BVH. Two kinds: the terrain-and-boxes of
 * raytree-ao (client/examples/ao), lit by a sky, and an OBJ mesh standing
 * in a closed room, lit by a patch of its ceiling, so that no path leaves
 * the scene. */
#ifndef PT_SCENE_H
#define PT_SCENE_H

#include <stddef.h>
#include <stdint.h>

#include <embree3/rtcore.h>

#include "client/examples/common/mesh.h"

/* The materials, one X-macro so the table and its names agree:
 * XX(name, albedo r, g, b, emission r, g, b). */
/* clang-format off */
#define PT_MATERIAL_MAP(XX)                                                    \
  XX(white, 0.75f, 0.75f, 0.75f, 0, 0, 0)                                      \
  XX(red, 0.75f, 0.14f, 0.11f, 0, 0, 0)                                        \
  XX(green, 0.15f, 0.60f, 0.16f, 0, 0, 0)                                      \
  XX(light, 0, 0, 0, 6.0f, 5.4f, 4.4f)                                         \
  XX(bunny, 0.80f, 0.74f, 0.60f, 0, 0, 0)                                      \
  XX(ground, 0.55f, 0.50f, 0.40f, 0, 0, 0)                                     \
  XX(box, 0.70f, 0.70f, 0.72f, 0, 0, 0)
/* clang-format on */

typedef enum {
#define XX(name, ar, ag, ab, er, eg, eb) PT_MAT_##name,
  PT_MATERIAL_MAP(XX)
#undef XX
      PT_MAT_COUNT
} pt_material_t;

typedef struct {
  float albedo[3];   /* diffuse reflectance */
  float emission[3]; /* radiance leaving an emitter */
} pt_material_desc_t;

/* The table of PT_MATERIAL_MAP, indexed by pt_material_t. */
extern const pt_material_desc_t pt_materials[PT_MAT_COUNT];

typedef struct {
  demo_mesh_t m; /* the triangles, each tagged with its pt_material_t */
  int sky;       /* 1: misses see the sky; 0: a closed room */
  float eye[3], fwd[3], right[3], up[3]; /* the camera, fwd normalized */
  float fov; /* tan of half the vertical field of view */
} pt_scene_t;

/* A G x G displaced terrain over [-1, 1]^2 (2 G^2 triangles) with
 * G^2 / 400 + 8 boxes on it, as in raytree-ao, and a camera above it. */
void pt_scene_terrain(pt_scene_t *s, int g);

/* The triangles of the Wavefront OBJ at path (v and f lines, polygons
 * fanned), scaled to stand on the floor of a closed 2 x 2 x 2 room with a
 * red left wall, a green right wall and a light in the ceiling; the camera
 * inside, by the front wall. Returns 0, or -1 when the file cannot be
 * read or holds no triangle. */
int pt_scene_room(pt_scene_t *s, const char *obj_path);

/* The BVH of s on dev. Release with rtcReleaseScene. */
RTCScene pt_scene_bvh(RTCDevice dev, const pt_scene_t *s);

/* The unit geometric normal of triangle prim. */
void pt_scene_normal(const pt_scene_t *s, unsigned prim, float n[3]);

/* Frees the arrays of s. */
void pt_scene_free(pt_scene_t *s);

#endif
