/* Shared definitions of every raytree kernel. The host concatenates the
 * kernel files, this one first, into one program behind the layouts it
 * shares with the kernels (server/engine/layout.h: RT_ROOTS, RT_DIMS, the
 * counter and bounds blocks); see server/engine/device.c. So no #include
 * paths are needed and PoCL's cache sees the whole source.
 *
 * Exactness (docs/ALGORITHM.md, "Exactness"): no contraction of a*b+c into
 * FMA, no fast-math options; u, v use a binary64 quotient. */
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

/* face byte of an invalid ray: RT_FACE_INVALID | reason (1..3) */
#define RT_FACE_INVALID 0x80
/* key of an invalid ray: sorts after every valid key (face 7) */
#define RT_KEY_INVALID 0xffffffffffffffffUL
/* runs up to this long get an insertion sort (kernels/sort.cl) */
#define RT_SMALL_RUN 48

/* any() and all() of a mask vector (the lanes' top bits) without
 * branches: PoCL's own test lane pair by lane pair, a compare and a
 * branch each, in the hot loops that call them once a group of rays. */
inline int any_set8(long8 m) {
  long4 a = m.lo | m.hi;
  long2 b = a.lo | a.hi;
  return (b.x | b.y) < 0;
}
inline int any_set16(int16 m) {
  int8 a = m.lo | m.hi;
  int4 b = a.lo | a.hi;
  int2 c = b.lo | b.hi;
  return (c.x | c.y) < 0;
}
inline int all_set8(long8 m) {
  long4 a = m.lo & m.hi;
  long2 b = a.lo & a.hi;
  return (b.x & b.y) < 0;
}
inline int all_set16(int16 m) {
  int8 a = m.lo & m.hi;
  int4 b = a.lo & a.hi;
  int2 c = b.lo & b.hi;
  return (c.x & c.y) < 0;
}

/* [begin, end) of the rays of work-item `gid` when each takes `chunk`. */
inline uint chunk_begin(uint gid, uint chunk, uint n) {
  ulong b = (ulong)gid * chunk;
  return b < n ? (uint)b : n;
}
inline uint chunk_end(uint gid, uint chunk, uint n) {
  ulong e = ((ulong)gid + 1) * chunk;
  return e < n ? (uint)e : n;
}

/* The end of the run of keys k[pos ..] that share key >> shift, before
 * `end`: galloping, then binary search. */
inline uint run_end(global const ulong *restrict k, uint pos, uint end,
                    uint shift) {
  const ulong cell = k[pos] >> shift;
  uint lo = pos, step = 1, hi;
  for (;;) {
    uint probe = lo + step;
    if (probe >= end || (k[probe] >> shift) != cell) {
      hi = probe < end ? probe : end;
      break;
    }
    lo = probe;
    step *= 2;
  }
  while (hi - lo > 1) { /* k[lo] is in the run; hi is past it or ends it */
    uint mid = lo + (hi - lo) / 2;
    if ((k[mid] >> shift) == cell)
      lo = mid;
    else
      hi = mid;
  }
  return hi;
}
