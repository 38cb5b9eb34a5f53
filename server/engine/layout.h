/* The memory layouts the host and the kernels share: which slot of a
 * counter block or a bounds block holds what. Both sides read this one
 * file: the host includes it, and the kernel loader puts it in front of the
 * kernel sources (scripts/embed_kernels.sh, server/engine/device.c), so the
 * two can never disagree. Plain #defines only: it is C and OpenCL C at
 * once. RT_ROOTS, RT_DIMS and RT_MAX_DEPTH repeat include/raytree/tree.h
 * token for token (a differing copy is a compile error on the host). */
#ifndef RT_LAYOUT_H
#define RT_LAYOUT_H

#define RT_ROOTS 6      /* faces -X, +X, -Y, +Y, -Z, +Z */
#define RT_DIMS 5       /* ox, oy, oz, u, v */
#define RT_MAX_DEPTH 11 /* 3 + 5 * 11 = 58 key bits */

/* A box: lo[RT_DIMS] then hi[RT_DIMS]. Node bounds are one box a node. */
#define RT_BOX_FLOATS (2 * RT_DIMS)
/* Root bounds: one box a face, [face][lo, hi][dim]. */
#define RT_BOUNDS_FLOATS (RT_ROOTS * RT_BOX_FLOATS)
/* Per work-item partials of classify: lo[face][dim], then hi[face][dim]. */
#define RT_PARTIAL_FLOATS (2 * RT_ROOTS * RT_DIMS)

/* A counter block, per work-item from classify and reduced to the totals:
 * rays per face at 0 .. RT_ROOTS - 1, then these. */
#define RT_CNT_INVALID RT_ROOTS             /* invalid rays */
#define RT_CNT_FIRST_INVALID (RT_ROOTS + 1) /* lowest invalid index */
#define RT_CNT_WHY (RT_ROOTS + 2)           /* its rt_ray_status_t */
#define RT_COUNTERS (RT_ROOTS + 3)          /* uints in a block */

/* The groups the keys stage writes its pairs in, each in index order:
 * one a face, then the invalid rays (docs/ALGORITHM.md, section 3). A
 * work-item's offsets are one uint a group. */
#define RT_GROUPS (RT_ROOTS + 1)
#define RT_GROUP_INVALID RT_ROOTS

/* Child slots of one parent in a tree level: one per 5-bit digit. */
#define RT_CHILD_SLOTS 32
/* Widest digit a device radix pass takes (its histogram lives in private
 * memory). */
#define RT_MAX_RADIX_BITS 10
/* Widest digit of the first sort where the keys stage counts it (face and
 * the first levels, docs/ALGORITHM.md section 3): its histogram and the
 * scatter's offsets live in private memory too. The program is built
 * with RT_COUNTED_BITS = this on a CPU and 0 elsewhere (device.c). */
#define RT_FLAT_BITS_MAX 11
#ifndef RT_COUNTED_BITS
#define RT_COUNTED_BITS RT_FLAT_BITS_MAX
#endif
/* Leaves of up to this many rays that leaf_order = index puts back in
 * index order (server/engine/leaves.c) are sorted by rt_index_sort, by
 * rank in private memory; longer ones by the radix sorts. */
#define RT_INDEX_SORT_MAX 64

/* Pairs a digit gathers before the global scatter writes them as whole
 * lines (RT_STREAM_STORES, kernels/sort.cl): two 64-byte lines of keys,
 * one of values. Its local memory holds that many pairs for each digit of
 * the widest digit the scatter takes, so the host enables it only where
 * the device has RT_STREAM_LOCAL_BYTES(widest bits) of local memory. */
#define RT_LINE_PAIRS 16
#define RT_STREAM_LOCAL_BYTES(bits) (12 * RT_LINE_PAIRS * (1 << (bits)))
/* Words of the #error that a compiler without the builtin stops at
 * (kernels/sort.cl): found in the build log, the host builds again
 * without streaming. */
#define RT_STREAM_STORES_REFUSED "RT_STREAM_STORES needs clang"

/* The records of the subtrees rt_subtree emits (kernels/subtree.cl): a node
 * a record of RT_REC_UINTS uints, children consecutive, indices relative to
 * the region of their segment. */
#define RT_REC_FIRST 0 /* offset of the node's first pair */
#define RT_REC_COUNT 1 /* its pairs */
#define RT_REC_CHILD 2 /* its first child's record, 0 for a leaf */
#define RT_REC_META 3  /* key digit | child count << RT_REC_COUNT_SHIFT */
#define RT_REC_UINTS 4
#define RT_REC_COUNT_SHIFT 8
/* What rt_subtree does with its segments: walk them as leaf_order = index
 * sorts, sort them into key order and walk them (or, coherent ones, walk
 * them as under index and sort each leaf), or only walk them (they are in
 * key order already). */
#define RT_SUBTREE_INDEX 0
#define RT_SUBTREE_KEY 1
#define RT_SUBTREE_WALK 2

#endif
