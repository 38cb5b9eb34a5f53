#include "server/engine/device.h"
#include "server/engine/layout.h"

#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>

/* The kernels as built into the library, and the layouts the host shares
 * with them (build/kernels_embedded.c, from server/engine/layout.h). */
extern const char rt_embedded_layout[];
extern const char rt_embedded_kernels[];

/* The program's files, concatenated in this order (common.cl first); the
 * Makefile's KERNELS lists the same for the embedded copy. */
static const char *const kernel_files[] = {
    "common.cl", "bounds.cl",  "classify.cl", "keys.cl",
    "sort.cl",   "subtree.cl", "tree.cl",     "node_bounds.cl",
};

static const char *const kernel_names[] = {
#define XX(name) #name,
    RT_KERNEL_MAP(XX)
#undef XX
};

const char *rt_kernel_name(rt_kernel_id_t k) {
  return k < RT_K_COUNT ? kernel_names[k] : "(no such kernel)";
}

/* The CL error codes raytree can meet, by name. */
/* clang-format off */
#define RT_CL_ERROR_MAP(XX)                                                    \
  XX(CL_SUCCESS)                                                               \
  XX(CL_DEVICE_NOT_FOUND)                                                      \
  XX(CL_DEVICE_NOT_AVAILABLE)                                                  \
  XX(CL_COMPILER_NOT_AVAILABLE)                                                \
  XX(CL_MEM_OBJECT_ALLOCATION_FAILURE)                                         \
  XX(CL_OUT_OF_RESOURCES)                                                      \
  XX(CL_OUT_OF_HOST_MEMORY)                                                    \
  XX(CL_BUILD_PROGRAM_FAILURE)                                                 \
  XX(CL_INVALID_VALUE)                                                         \
  XX(CL_INVALID_DEVICE)                                                        \
  XX(CL_INVALID_CONTEXT)                                                       \
  XX(CL_INVALID_COMMAND_QUEUE)                                                 \
  XX(CL_INVALID_MEM_OBJECT)                                                    \
  XX(CL_INVALID_BUFFER_SIZE)                                                   \
  XX(CL_INVALID_PROGRAM)                                                       \
  XX(CL_INVALID_PROGRAM_EXECUTABLE)                                            \
  XX(CL_INVALID_KERNEL_NAME)                                                   \
  XX(CL_INVALID_KERNEL)                                                        \
  XX(CL_INVALID_ARG_INDEX)                                                     \
  XX(CL_INVALID_ARG_VALUE)                                                     \
  XX(CL_INVALID_ARG_SIZE)                                                      \
  XX(CL_INVALID_KERNEL_ARGS)                                                   \
  XX(CL_INVALID_WORK_DIMENSION)                                                \
  XX(CL_INVALID_WORK_GROUP_SIZE)                                               \
  XX(CL_INVALID_WORK_ITEM_SIZE)                                                \
  XX(CL_INVALID_GLOBAL_OFFSET)                                                 \
  XX(CL_INVALID_EVENT_WAIT_LIST)                                               \
  XX(CL_INVALID_OPERATION)                                                     \
  XX(CL_INVALID_BUILD_OPTIONS)                                                 \
  XX(CL_INVALID_GLOBAL_WORK_SIZE)
/* clang-format on */

const char *rt_cl_error_name(cl_int status) {
  switch (status) {
#define XX(code)                                                               \
  case code:                                                                   \
    return #code;
    RT_CL_ERROR_MAP(XX)
#undef XX
  default:
    return "CL_UNKNOWN_ERROR";
  }
}

rt_code_t rt_cl_fail(rt_error_t *err, const char *call, cl_int status) {
  return rt_set_error(err, RT_EDEVICE_ERROR, "%s failed: %s (%d)", call,
                      rt_cl_error_name(status), (int)status);
}

/* Reads one kernel file and appends it to *src (of *len bytes, NUL
 * terminated). On failure *src is unchanged and still the caller's to
 * free. */
static rt_code_t append_file(const char *dir, const char *name, char **src,
                             size_t *len, rt_error_t *err) {
  char path[4096];
  snprintf(path, sizeof(path), "%s/%s", dir, name);
  FILE *f = fopen(path, "rb");
  if (f == NULL)
    return rt_set_error(err, RT_EIO,
                        "cannot read kernel file %s; point RAYTREE_KERNELS "
                        "at a folder holding the kernel .cl files, or unset "
                        "it to use the kernels built into the library",
                        path);
  long size = -1;
  if (fseek(f, 0, SEEK_END) == 0)
    size = ftell(f);
  if (size < 0 || fseek(f, 0, SEEK_SET) != 0) {
    fclose(f);
    return rt_set_error(err, RT_EIO, "cannot find the size of %s", path);
  }
  char *grown = realloc(*src, *len + (size_t)size + 2);
  if (grown == NULL) {
    fclose(f);
    return rt_set_error(err, RT_EOUT_OF_MEMORY, "cannot load %s", path);
  }
  *src = grown;
  size_t got = fread(*src + *len, 1, (size_t)size, f);
  fclose(f);
  *len += got;
  (*src)[(*len)++] = '\n';
  (*src)[*len] = '\0';
  return RT_EOK;
}

/* Picks the device named by spec: "" (first GPU, else first device), "cpu",
 * "gpu", or "P:D". */
static rt_code_t pick_device(rt_device_t *dev, const char *spec,
                             rt_error_t *err) {
  cl_platform_id plats[16];
  cl_uint n_plat = 0;
  cl_int st = clGetPlatformIDs(16, plats, &n_plat);
  if (st != CL_SUCCESS || n_plat == 0)
    return rt_set_error(err, RT_ENO_DEVICE,
                        "no OpenCL platform found (%s); install an OpenCL "
                        "driver, e.g. apt-get install pocl-opencl-icd",
                        rt_cl_error_name(st));
  if (spec == NULL)
    spec = "";
  unsigned want_p = 0, want_d = 0;
  int by_index = sscanf(spec, "%u:%u", &want_p, &want_d) == 2;
  if (!by_index && *spec && strcmp(spec, "cpu") && strcmp(spec, "gpu"))
    return rt_set_error(err, RT_EINVALID_ARGUMENT,
                        "device must be cpu, gpu or PLATFORM:DEVICE (e.g. "
                        "0:0), got '%s'",
                        spec);
  for (int pass = 0; pass < 2; pass++) {
    for (cl_uint p = 0; p < n_plat; p++) {
      cl_device_id devs[16];
      cl_uint n_dev = 0;
      if (clGetDeviceIDs(plats[p], CL_DEVICE_TYPE_ALL, 16, devs, &n_dev) !=
          CL_SUCCESS)
        continue;
      for (cl_uint d = 0; d < n_dev; d++) {
        cl_device_type type;
        clGetDeviceInfo(devs[d], CL_DEVICE_TYPE, sizeof(type), &type, NULL);
        int gpu = (type & CL_DEVICE_TYPE_GPU) != 0;
        int ok;
        if (by_index)
          ok = p == want_p && d == want_d;
        else if (!strcmp(spec, "cpu"))
          ok = (type & CL_DEVICE_TYPE_CPU) != 0;
        else if (!strcmp(spec, "gpu"))
          ok = gpu;
        else
          ok = pass == 1 || gpu; /* default: a GPU first, then anything */
        if (ok) {
          dev->platform = plats[p];
          dev->device = devs[d];
          dev->is_gpu = gpu;
          return RT_EOK;
        }
      }
    }
    if (*spec)
      break;
  }
  return rt_set_error(err, RT_ENO_DEVICE,
                      "no OpenCL device matches '%s'; clinfo lists them", spec);
}

/* Reads what the engine needs to know of the picked device, and checks it
 * can run the kernels (OpenCL 1.2, cl_khr_fp64). */
static rt_code_t query_device(rt_device_t *dev, rt_error_t *err) {
  char dname[128] = "", pname[96] = "", ext[8192] = "", ver[128] = "";
  clGetDeviceInfo(dev->device, CL_DEVICE_NAME, sizeof(dname), dname, NULL);
  clGetPlatformInfo(dev->platform, CL_PLATFORM_NAME, sizeof(pname), pname,
                    NULL);
  clGetDeviceInfo(dev->device, CL_DEVICE_EXTENSIONS, sizeof(ext), ext, NULL);
  clGetDeviceInfo(dev->device, CL_DEVICE_VERSION, sizeof(ver), ver, NULL);
  clGetDeviceInfo(dev->device, CL_DEVICE_MAX_COMPUTE_UNITS,
                  sizeof(dev->compute_units), &dev->compute_units, NULL);
  clGetDeviceInfo(dev->device, CL_DEVICE_MAX_MEM_ALLOC_SIZE,
                  sizeof(dev->max_alloc), &dev->max_alloc, NULL);
  clGetDeviceInfo(dev->device, CL_DEVICE_GLOBAL_MEM_SIZE,
                  sizeof(dev->global_mem), &dev->global_mem, NULL);
  /* A smaller allocation limit, to test what a batch too big for the
   * device does without a device that small. */
  const char *cap = getenv("RAYTREE_MAX_ALLOC");
  if (cap != NULL && strtoull(cap, NULL, 10) > 0 &&
      strtoull(cap, NULL, 10) < dev->max_alloc)
    dev->max_alloc = strtoull(cap, NULL, 10);
  snprintf(dev->name, sizeof(dev->name), "%s (%s, %s)", dname,
           dev->is_gpu ? "GPU" : "CPU", pname);
  unsigned major = 0, minor = 0;
  if (sscanf(ver, "OpenCL %u.%u", &major, &minor) != 2 ||
      major * 10 + minor < 12)
    return rt_set_error(err, RT_ENO_DEVICE,
                        "device %s reports '%s'; raytree needs OpenCL 1.2 "
                        "or later",
                        dev->name, ver);
  if (strstr(ext, "cl_khr_fp64") == NULL)
    return rt_set_error(err, RT_ENO_DEVICE,
                        "device %s lacks cl_khr_fp64, which the exact u, v "
                        "quotients and cell estimates need; choose another "
                        "device with --device",
                        dev->name);
  /* PoCL runs a work-group on one thread: one work-item per group, each on
   * a contiguous chunk, is its fastest shape (POCL_NOTES pitfall 4). */
  dev->local_size = dev->is_gpu ? 64 : 1;
  dev->counted_bits = dev->is_gpu ? 0 : RT_FLAT_BITS_MAX;
  /* The scatter's lines live in local memory (kernels/sort.cl): 384 KiB
   * for an 11-bit digit; PoCL's CPU device has 2 MiB. */
  cl_ulong local_mem = 0;
  clGetDeviceInfo(dev->device, CL_DEVICE_LOCAL_MEM_SIZE, sizeof(local_mem),
                  &local_mem, NULL);
  unsigned widest = dev->counted_bits > RT_MAX_RADIX_BITS ? dev->counted_bits
                                                          : RT_MAX_RADIX_BITS;
  dev->stream_stores =
      !dev->is_gpu && local_mem >= (cl_ulong)RT_STREAM_LOCAL_BYTES(widest);
  return RT_EOK;
}

/* The kernel sources: the embedded ones, unless a folder of .cl files is
 * named (for working on the kernels without relinking). Sets *src to a
 * copy the caller frees (NULL for the embedded kernels), *text to the
 * sources and *from to where they came from. The layouts always come from
 * the host's own copy (rt_embedded_layout), so they match the host. */
static rt_code_t kernel_source(const rt_engine_config_t *cfg, char **src,
                               const char **text, const char **from,
                               rt_error_t *err) {
  const char *dir = cfg && cfg->kernel_dir ? cfg->kernel_dir : NULL;
  if (dir == NULL)
    dir = getenv("RAYTREE_KERNELS");
  *src = NULL;
  *text = rt_embedded_kernels;
  *from = "(built in)";
  if (dir == NULL || *dir == '\0')
    return RT_EOK;
  size_t len = 0;
  for (size_t i = 0; i < sizeof(kernel_files) / sizeof(*kernel_files); i++) {
    rt_code_t rc = append_file(dir, kernel_files[i], src, &len, err);
    if (rc != RT_EOK)
      return rc;
  }
  *text = *src;
  *from = dir;
  return RT_EOK;
}

/* The program's build log, whole and NUL-terminated (free it), or NULL. */
static char *build_log(const rt_device_t *dev) {
  size_t size = 0;
  if (clGetProgramBuildInfo(dev->program, dev->device, CL_PROGRAM_BUILD_LOG, 0,
                            NULL, &size) != CL_SUCCESS)
    return NULL;
  char *log = malloc(size + 1);
  if (log != NULL &&
      clGetProgramBuildInfo(dev->program, dev->device, CL_PROGRAM_BUILD_LOG,
                            size, log, NULL) != CL_SUCCESS) {
    free(log);
    return NULL;
  }
  if (log != NULL)
    log[size] = 0;
  return log;
}

/* Builds the program from the layouts and the kernel sources, with the
 * build log in the error when it fails, and creates every kernel. */
static rt_code_t build_program(rt_device_t *dev, const char *text,
                               const char *from, rt_error_t *err) {
  cl_int st;
  const char *parts[] = {rt_embedded_layout, text};
  for (;;) {
    dev->program = clCreateProgramWithSource(dev->context, 2, parts, NULL, &st);
    if (st != CL_SUCCESS)
      return rt_cl_fail(err, "clCreateProgramWithSource", st);
    /* The private histograms of a counted first sort only where it runs;
     * the scatter's lines in local memory likewise (kernels/sort.cl). */
    char options[96];
    snprintf(options, sizeof(options),
             "-cl-std=CL1.2 -DRT_COUNTED_BITS=%u -DRT_STREAM_STORES=%u",
             dev->counted_bits, dev->stream_stores);
    st = clBuildProgram(dev->program, 1, &dev->device, options, NULL, NULL);
    if (st == CL_SUCCESS || !dev->stream_stores)
      break;
    /* A compiler without clang's non-temporal builtin refuses the streamed
     * scatter (its #error, kernels/sort.cl): build once more without it.
     * Any other failure is the kernels' own, and reported. */
    char *log = build_log(dev);
    int refused = log != NULL && strstr(log, RT_STREAM_STORES_REFUSED);
    free(log);
    if (!refused)
      break;
    clReleaseProgram(dev->program);
    dev->program = NULL;
    dev->stream_stores = 0;
  }
  if (st != CL_SUCCESS) {
    char *log = build_log(dev);
    rt_code_t rc = rt_set_error(err, RT_EDEVICE_ERROR,
                                "building kernels from %s failed (%s):\n%s",
                                from, rt_cl_error_name(st), log ? log : "");
    free(log);
    return rc;
  }
  for (int k = 0; k < RT_K_COUNT; k++) {
    dev->kernel[k] = clCreateKernel(dev->program, kernel_names[k], &st);
    if (st != CL_SUCCESS)
      return rt_cl_fail(err, kernel_names[k], st);
    /* The argument binder checks every launch binds exactly this many. */
    st = clGetKernelInfo(dev->kernel[k], CL_KERNEL_NUM_ARGS,
                         sizeof(dev->n_args[k]), &dev->n_args[k], NULL);
    if (st != CL_SUCCESS)
      return rt_cl_fail(err, "clGetKernelInfo (CL_KERNEL_NUM_ARGS)", st);
  }
  return RT_EOK;
}

rt_code_t rt_device_open(rt_device_t *dev, const rt_engine_config_t *cfg,
                         rt_error_t *err) {
  memset(dev, 0, sizeof(*dev));
  char *src = NULL;
  const char *text, *from;
  cl_int st;
  rt_code_t rc = pick_device(dev, cfg ? cfg->device : NULL, err);
  if (rc != RT_EOK || (rc = query_device(dev, err)) != RT_EOK)
    return rc;
  dev->context = clCreateContext(NULL, 1, &dev->device, NULL, NULL, &st);
  if (st != CL_SUCCESS) {
    rc = rt_cl_fail(err, "clCreateContext", st);
    goto error;
  }
  dev->queue = clCreateCommandQueue(dev->context, dev->device, 0, &st);
  if (st != CL_SUCCESS) {
    rc = rt_cl_fail(err, "clCreateCommandQueue", st);
    goto error;
  }
  if ((rc = kernel_source(cfg, &src, &text, &from, err)) != RT_EOK ||
      (rc = build_program(dev, text, from, err)) != RT_EOK)
    goto error;
  if (cfg && cfg->verbose)
    fprintf(stderr, "raytree: device %s, %u compute units, kernels from %s\n",
            dev->name, dev->compute_units, from);
  free(src);
  return RT_EOK;

error:
  free(src);
  rt_device_close(dev);
  return rc;
}

void rt_device_release(rt_device_t *dev, rt_buffer_id_t id) {
  if (dev->host_mem[id] && dev->queue)
    clFinish(dev->queue);
  if (dev->buf[id])
    clReleaseMemObject(dev->buf[id]);
  if (dev->host_mapped[id])
    munmap(dev->host_mem[id], dev->host_mapped[id]);
  else
    free(dev->host_mem[id]);
  dev->buf[id] = NULL;
  dev->host_mem[id] = NULL;
  dev->host_mapped[id] = 0;
  dev->buf_size[id] = 0;
}

void rt_device_close(rt_device_t *dev) {
  for (int b = 0; b < RT_BUF_COUNT; b++)
    rt_device_release(dev, (rt_buffer_id_t)b);
  for (int k = 0; k < RT_K_COUNT; k++)
    if (dev->kernel[k])
      clReleaseKernel(dev->kernel[k]);
  if (dev->program)
    clReleaseProgram(dev->program);
  if (dev->queue)
    clReleaseCommandQueue(dev->queue);
  if (dev->context)
    clReleaseContext(dev->context);
  memset(dev, 0, sizeof(*dev));
}

/* A CPU buffer's memory, allocated and touched here so that a shortage is
 * an answer now rather than an abort inside PoCL at the next launch (it
 * allocates lazily), and so that the first build after start-up pays no
 * page faults once rt_engine_warm has reserved the buffers. */
/* Buffers of at least this many bytes get their own mapping, on 2 MiB
 * boundaries, and ask for transparent huge pages: the sorts scatter across
 * megabytes, and with 4 KiB pages every pass misses the TLB (Debian's
 * kernels grant huge pages only where asked, `madvise`). A mapping of
 * their own, not the heap: advice given on heap memory outlives the buffer
 * and makes the process's later mallocs fault in huge pages (a daemon's
 * first answer took 3x its tenth that way). */
#define RT_HUGE_BYTES ((size_t)2 << 20)

/* bytes of zeroed memory on huge pages where the kernel grants them, in a
 * mapping of its own (rounded up to whole huge pages, *mapped); NULL when
 * out of address space. */
static void *map_huge(size_t bytes, size_t *mapped) {
  size_t len = (bytes + RT_HUGE_BYTES - 1) / RT_HUGE_BYTES * RT_HUGE_BYTES;
  char *m = mmap(NULL, len + RT_HUGE_BYTES, PROT_READ | PROT_WRITE,
                 MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (m == MAP_FAILED)
    return NULL;
  /* Keep the aligned len bytes inside, give back the rest. */
  size_t head = (RT_HUGE_BYTES - (uintptr_t)m % RT_HUGE_BYTES) % RT_HUGE_BYTES;
  if (head)
    munmap(m, head);
  if (RT_HUGE_BYTES - head)
    munmap(m + head + len, RT_HUGE_BYTES - head);
  (void)madvise(m + head, len, MADV_HUGEPAGE); /* advice: may be refused */
  *mapped = len;
  return m + head;
}

static rt_code_t commit_host_memory(rt_device_t *dev, rt_buffer_id_t id,
                                    size_t bytes, rt_error_t *err) {
  void *p = NULL;
  size_t mapped = 0;
  if (bytes >= RT_HUGE_BYTES)
    p = map_huge(bytes, &mapped);
  else if (posix_memalign(&p, 4096, bytes) != 0)
    p = NULL;
  if (p == NULL)
    return rt_set_error(err, RT_EOUT_OF_MEMORY,
                        "out of memory for a %zu-byte device buffer; send "
                        "smaller batches or give raytreed more memory",
                        bytes);
  memset(p, 0, bytes); /* commit it now */
  dev->host_mem[id] = p;
  dev->host_mapped[id] = mapped;
  return RT_EOK;
}

rt_code_t rt_device_reserve(rt_device_t *dev, rt_buffer_id_t id, size_t bytes,
                            rt_error_t *err) {
  if (bytes == 0)
    bytes = 64;
  if (dev->buf[id] && dev->buf_size[id] >= bytes)
    return RT_EOK;
  if (bytes > dev->max_alloc)
    return rt_set_error(err, RT_EDEVICE_ERROR,
                        "the batch needs a %zu-byte device buffer; device %s "
                        "allows at most %llu: send smaller batches",
                        bytes, dev->name, (unsigned long long)dev->max_alloc);
  rt_device_release(dev, id);
  /* Grow by a quarter more than asked, so a slowly growing stream of
   * batches does not reallocate every time. */
  size_t want = bytes + bytes / 4;
  if (want > dev->max_alloc)
    want = bytes;
  cl_int st;
  if (dev->is_gpu) {
    dev->buf[id] =
        clCreateBuffer(dev->context, CL_MEM_READ_WRITE, want, NULL, &st);
  } else {
    rt_code_t rc = commit_host_memory(dev, id, want, err);
    if (rc != RT_EOK)
      return rc;
    dev->buf[id] =
        clCreateBuffer(dev->context, CL_MEM_READ_WRITE | CL_MEM_USE_HOST_PTR,
                       want, dev->host_mem[id], &st);
  }
  if (st != CL_SUCCESS) {
    dev->buf[id] = NULL;
    rt_device_release(dev, id);
    return rt_cl_fail(err, "clCreateBuffer", st);
  }
  dev->buf_size[id] = want;
  return RT_EOK;
}
