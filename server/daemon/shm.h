/* Shared-memory regions of one connection (docs/PROTOCOL.md section 12):
 * memfds a client registered, each checked (sealed against shrinking, its
 * size by fstat), mapped once and reused by many builds. Builds hold a
 * reference; a region unregistered while builds use it is unmapped when
 * the last one is done. Mapped bytes count against the server's
 * --max-buffered-bytes and the connection's --max-shm-bytes; a region may
 * never take the room of one largest frame (--max-frame-bytes) out of
 * --max-buffered-bytes, so inline clients are never locked out. */
#ifndef RT_SHM_H
#define RT_SHM_H

#include <stdint.h>
#include <uv.h>

#include "proto/codec.h"

typedef struct {
  uint32_t id;   /* 0: a free slot */
  int gone;      /* unregistered: unmapped once refs drop to 0 */
  unsigned refs; /* builds queued or running on it */
  uint8_t *base; /* the mapping (MAP_SHARED, read and write) */
  uint64_t size; /* bytes mapped: the file's size when registered */
} rt_shm_region_t;

typedef struct {
  rt_shm_region_t *slot; /* max_regions slots, allocated at the first */
  uint32_t n_slots;
  uint32_t next_id;   /* ids count up from 1, never reused */
  uint64_t mapped;    /* bytes mapped for this connection */
  uint64_t *buffered; /* the server's count of held request bytes */
  uv_loop_t *loop;    /* unmappings go to its thread pool; NULL: here */
} rt_regions_t;

/* The limits a registration is checked against. */
typedef struct {
  uint32_t max_regions;        /* --max-regions, per connection */
  uint64_t max_shm_bytes;      /* --max-shm-bytes, per connection */
  uint64_t max_buffered_bytes; /* --max-buffered-bytes, over all */
  uint64_t max_frame_bytes;    /* --max-frame-bytes: the room of one frame
                                  that regions never take */
} rt_shm_limits_t;

/* Registers the memfd fd (always closed here, mapped or not): checks its
 * seals and size (want_size, when not 0, must be its size), the limits,
 * then maps it. RT_EOK with *id and *size, or RT_EINVALID_ARGUMENT,
 * RT_EBUSY (a budget) or RT_EOUT_OF_MEMORY with a message. */
rt_code_t rt_regions_add(rt_regions_t *r, const rt_shm_limits_t *lim, int fd,
                         uint64_t want_size, uint32_t *id, uint64_t *size,
                         rt_error_t *err);

/* The live region with this id, or NULL with err saying so. */
rt_shm_region_t *rt_regions_find(rt_regions_t *r, uint32_t id, rt_error_t *err);

/* Checks a build's ranges against the region: every range inside it and
 * aligned (floats at 4 bytes, the answer at 8). RT_EOK or
 * RT_EINVALID_ARGUMENT naming the field. */
rt_code_t rt_region_check_build(const rt_shm_region_t *g,
                                const rt_proto_shm_build_t *req,
                                rt_error_t *err);

/* A build is done with g: unmaps it when it was unregistered and this was
 * its last build. */
void rt_region_unref(rt_regions_t *r, rt_shm_region_t *g);

/* Unregisters id: unmapped now, or when its last build is done. */
rt_code_t rt_regions_remove(rt_regions_t *r, uint32_t id, rt_error_t *err);

/* Unmaps every region (the connection is gone and no build refers to any)
 * and frees the table. */
void rt_regions_clear(rt_regions_t *r);

#endif
