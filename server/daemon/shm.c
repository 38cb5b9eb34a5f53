/* Shared-memory regions (shm.h). Nothing a client does to its memfd after
 * registering can hurt the daemon: the file cannot shrink (F_SEAL_SHRINK),
 * so every mapped byte stays backed and no access can raise SIGBUS; it may
 * grow, but only the size seen at registration is mapped and used. Only
 * tmpfs memfds are taken: a hole punched in one (F_SEAL_SHRINK does not
 * stop fallocate(PUNCH_HOLE)) reads back as zeros, while in a hugetlbfs
 * memfd (MFD_HUGETLB) the page may not come back and the access would
 * raise SIGBUS. The
 * client can still write while the engine reads its rays: that can give
 * it a wrong tree, never a crash (docs/PROTOCOL.md section 12.5). */
#include "server/daemon/shm.h"

#include <errno.h>
#include <fcntl.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <sys/vfs.h>
#include <unistd.h>
#include <uv.h>

#include <linux/magic.h>

/* Checks what fd is before mapping it: a memfd sealed against shrinking,
 * of a size that fits the limits. RT_EOK with *size. */
static rt_code_t check_fd(const rt_regions_t *r, const rt_shm_limits_t *lim,
                          int fd, uint64_t want_size, uint64_t *size,
                          rt_error_t *err) {
  int seals = fcntl(fd, F_GET_SEALS);
  if (seals < 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the descriptor is not a sealable memfd (F_GET_SEALS: "
                        "%s): create it with memfd_create(name, "
                        "MFD_ALLOW_SEALING)",
                        strerror(errno));
  if (!(seals & F_SEAL_SHRINK))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the memfd is not sealed against shrinking: call "
                        "fcntl(fd, F_ADD_SEALS, F_SEAL_SHRINK) after "
                        "ftruncate and before sending it");
  struct stat st;
  if (fstat(fd, &st) < 0 || !S_ISREG(st.st_mode))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "cannot fstat the memfd: send a memfd");
  struct statfs fs;
  if (fstatfs(fd, &fs) < 0 || fs.f_type != TMPFS_MAGIC)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the memfd is not on tmpfs (a hugetlbfs memfd, "
                        "MFD_HUGETLB, can fault after a hole punch): create "
                        "it with memfd_create(name, MFD_ALLOW_SEALING) "
                        "without MFD_HUGETLB");
  *size = (uint64_t)st.st_size;
  if (*size == 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the memfd holds 0 bytes: ftruncate it to the size "
                        "of its rays and answers first");
  if (want_size != 0 && want_size != *size)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "the memfd holds %llu bytes, not the %llu the "
                        "request says",
                        (unsigned long long)*size,
                        (unsigned long long)want_size);
  if (*size > lim->max_shm_bytes - r->mapped)
    return rt_set_error(err, RT_EBUSY,
                        "a region of %llu bytes would take this connection "
                        "past %llu mapped bytes (--max-shm-bytes; %llu "
                        "mapped now): unregister a region or use a smaller "
                        "one",
                        (unsigned long long)*size,
                        (unsigned long long)lim->max_shm_bytes,
                        (unsigned long long)r->mapped);
  /* Regions leave one largest frame's room free: registered regions
   * would otherwise hold the budget for good and refuse every inline
   * frame (BUSY, closed). */
  uint64_t room = lim->max_buffered_bytes > lim->max_frame_bytes
                      ? lim->max_buffered_bytes - lim->max_frame_bytes
                      : 0;
  if (*r->buffered > room || *size > room - *r->buffered)
    return rt_set_error(err, RT_EBUSY,
                        "a region of %llu bytes does not fit: the daemon "
                        "holds %llu bytes of requests and regions, and "
                        "regions must leave one frame (--max-frame-bytes "
                        "%llu) of --max-buffered-bytes %llu free: retry "
                        "later, use a smaller region, or raise "
                        "--max-buffered-bytes",
                        (unsigned long long)*size,
                        (unsigned long long)*r->buffered,
                        (unsigned long long)lim->max_frame_bytes,
                        (unsigned long long)lim->max_buffered_bytes);
  return RT_EOK;
}

/* A free slot of the table (allocated at the first registration). */
static rt_shm_region_t *free_slot(rt_regions_t *r, const rt_shm_limits_t *lim,
                                  rt_error_t *err) {
  if (r->slot == NULL) {
    r->slot = calloc(lim->max_regions, sizeof(*r->slot));
    if (r->slot == NULL) {
      rt_set_error(err, RT_EOUT_OF_MEMORY, "out of memory for a region");
      return NULL;
    }
    r->n_slots = lim->max_regions;
  }
  for (uint32_t i = 0; i < r->n_slots; i++)
    if (r->slot[i].id == 0 && r->slot[i].base == NULL)
      return &r->slot[i];
  rt_set_error(err, RT_EBUSY,
               "this connection has %u regions registered (--max-regions): "
               "unregister one first, or reuse one for many builds",
               r->n_slots);
  return NULL;
}

rt_code_t rt_regions_add(rt_regions_t *r, const rt_shm_limits_t *lim, int fd,
                         uint64_t want_size, uint32_t *id, uint64_t *size,
                         rt_error_t *err) {
  rt_shm_region_t *g = NULL;
  rt_code_t rc = check_fd(r, lim, fd, want_size, size, err);
  if (rc == RT_EOK && (g = free_slot(r, lim, err)) == NULL)
    rc = err->code;
  void *base = MAP_FAILED;
  /* Not MAP_POPULATE: faulting a 1 GiB region in takes most of a second,
   * and this runs on the loop thread. A page is faulted in once, by the
   * first build that reads or writes it, on the device thread. */
  if (rc == RT_EOK && (base = mmap(NULL, (size_t)*size, PROT_READ | PROT_WRITE,
                                   MAP_SHARED, fd, 0)) == MAP_FAILED)
    rc = rt_set_error(
        err, errno == ENOMEM ? RT_EOUT_OF_MEMORY : RT_EINVALID_ARGUMENT,
        "cannot map the memfd (%s): send a memfd opened for "
        "reading and writing, not sealed against writes",
        strerror(errno));
  close(fd);
  if (rc != RT_EOK)
    return rc;
  g->base = base;
  g->size = *size;
  g->refs = 0;
  g->gone = 0;
  g->id = *id = ++r->next_id;
  r->mapped += *size;
  *r->buffered += *size;
  return RT_EOK;
}

rt_shm_region_t *rt_regions_find(rt_regions_t *r, uint32_t id,
                                 rt_error_t *err) {
  for (uint32_t i = 0; id != 0 && i < r->n_slots; i++)
    if (r->slot[i].id == id && !r->slot[i].gone)
      return &r->slot[i];
  rt_set_error(err, RT_EINVALID_ARGUMENT,
               "no region %u is registered on this connection: register a "
               "memfd first (REGISTER_REGION) and name the id it answers",
               id);
  return NULL;
}

/* Whether [off, off + len) lies inside size bytes, without overflow. */
static int inside(uint64_t off, uint64_t len, uint64_t size) {
  return off <= size && len <= size - off;
}

static rt_code_t check_range(const char *what, uint64_t off, uint64_t len,
                             unsigned align, uint64_t size, rt_error_t *err) {
  if (off % align != 0)
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "%s %llu is not a multiple of %u", what,
                        (unsigned long long)off, align);
  if (!inside(off, len, size))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "%s %llu with %llu bytes from it lies outside the "
                        "region of %llu bytes: give an offset inside it, or "
                        "register a larger region",
                        what, (unsigned long long)off, (unsigned long long)len,
                        (unsigned long long)size);
  return RT_EOK;
}

rt_code_t rt_region_check_build(const rt_shm_region_t *g,
                                const rt_proto_shm_build_t *req,
                                rt_error_t *err) {
  uint64_t ray_bytes = 12 * (uint64_t)req->n_rays;
  rt_code_t rc;
  if ((rc = check_range("origins_offset", req->origins_offset, ray_bytes, 4,
                        g->size, err)) != RT_EOK ||
      (rc = check_range("directions_offset", req->directions_offset, ray_bytes,
                        4, g->size, err)) != RT_EOK)
    return rc;
  return check_range("out_offset", req->out_offset, req->out_size, 8, g->size,
                     err);
}

/* An unmapping handed to libuv's thread pool. */
typedef struct {
  uv_work_t req;
  void *base;
  size_t size;
} unmap_work_t;

static void unmap_work(uv_work_t *req) {
  unmap_work_t *u = req->data;
  munmap(u->base, u->size);
}

static void unmap_done(uv_work_t *req, int status) {
  (void)status; /* never cancelled: nothing cancels it */
  free(req->data);
}

/* munmap takes time in proportion to the pages a client's builds faulted
 * in (tens of ms for a used 1 GiB region): off the loop thread when there
 * is a loop. The region's bytes leave the budgets at once; the pool's
 * thread holds the mapping, not the region. */
static void unmap_memory(rt_regions_t *r, void *base, size_t size) {
  unmap_work_t *u = r->loop != NULL ? malloc(sizeof(*u)) : NULL;
  if (u != NULL) {
    *u = (unmap_work_t){.base = base, .size = size};
    u->req.data = u;
    if (uv_queue_work(r->loop, &u->req, unmap_work, unmap_done) == 0)
      return;
    free(u);
  }
  munmap(base, size);
}

static void unmap(rt_regions_t *r, rt_shm_region_t *g) {
  unmap_memory(r, g->base, (size_t)g->size);
  r->mapped -= g->size;
  *r->buffered -= g->size;
  memset(g, 0, sizeof(*g));
}

void rt_region_unref(rt_regions_t *r, rt_shm_region_t *g) {
  if (--g->refs == 0 && g->gone)
    unmap(r, g);
}

rt_code_t rt_regions_remove(rt_regions_t *r, uint32_t id, rt_error_t *err) {
  rt_shm_region_t *g = rt_regions_find(r, id, err);
  if (g == NULL)
    return RT_EINVALID_ARGUMENT;
  g->gone = 1;
  if (g->refs == 0)
    unmap(r, g);
  return RT_EOK;
}

void rt_regions_clear(rt_regions_t *r) {
  for (uint32_t i = 0; i < r->n_slots; i++)
    if (r->slot[i].base != NULL)
      unmap(r, &r->slot[i]);
  free(r->slot);
  r->slot = NULL;
  r->n_slots = 0;
}
