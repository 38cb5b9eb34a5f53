/* The engine's tuning constants, each with the reason for its value. What
 * each was measured at, and what else was tried, is in docs/bench/tried.md;
 * docs/ALGORITHM.md describes the parts they tune. The engine fields that
 * tests lower (e->local_max, e->number_apart, e->stream_min_pairs,
 * e->host_max: state.h) start from these. The limits the kernels share
 * (RT_MAX_RADIX_BITS, RT_FLAT_BITS_MAX, RT_INDEX_SORT_MAX, RT_LINE_PAIRS)
 * are in layout.h, which the kernels read too. */
#ifndef RT_TUNING_H
#define RT_TUNING_H

#include "server/engine/layout.h"

/* Widest radix digit of one device sort pass (sort.c): more bits mean
 * fewer passes but a histogram that spills out of L1 on a CPU. */
#define RT_SORT_PASS_BITS 8
#if RT_SORT_PASS_BITS > RT_MAX_RADIX_BITS
#error "a sort pass is wider than the kernels' histograms"
#endif

/* Segments up to this many pairs are sorted whole by one work-item
 * (rt_sort_local); longer ones by blocked radix passes over the device.
 * Even past the cache, one work-item's radix passes beat blocked passes,
 * each with a copy back, over a few long segments. */
#define RT_LOCAL_MAX 1048576
/* Under leaf_order = index the local sort of a node up to this many pairs
 * walks its subtree, a pass a level, within cache; a longer one is sorted
 * whole by key, as under key order, which beats blocked passes a level.
 * The warm-up lowers the local sort's limit to it (warm.c). */
#define RT_LOCAL_MAX_TREE 65536
/* The first, global sort goes deep enough to bring the segments of an even
 * batch below this many pairs (sort.c, rt_plan_first_sort): each segment is
 * then one work-item's in-cache sort and walk, and longer ones are too few
 * to keep the compute units busy, while a deeper first sort costs more
 * than the local sorts save. */
#define RT_LOCAL_TARGET 32768
/* The longest node for which the in-cache sort also emits the subtree
 * below it (rt_sort_subtree): longer ones are few, and one work-item's sort
 * and walk of one would leave the other compute units idle. Nodes already
 * sorted are walked up to the local sort's limit (tree.c, walk_candidate). */
#define RT_SUBTREE_MAX RT_LOCAL_MAX_TREE
/* The longest segment for which the local sort gives each work-item its
 * own scratch region (sort.c, rt_local_setup), reused segment after
 * segment so that it stays in cache; past it the region would not. */
#define RT_LOCAL_REGION 65536
/* The local sort radix-sorts this many levels past those the tree needs
 * (tree.c): the perm orders rays inside leaves by full key anyway, and a
 * radix pass in cache is cheaper than insertion-sorting the runs it
 * leaves. */
#define RT_LOCAL_EXTRA_LEVELS 2

/* A global radix pass over this many pairs or more writes them with
 * non-temporal stores where the device has them (sort.c, stream_pass):
 * 12 bytes a pair, 6 MiB, past this machine's two 2 MiB L2 caches, so the
 * pairs go to memory anyway; shorter passes keep them in cache for the
 * next one. */
#define RT_STREAM_MIN_PAIRS 524288

/* Levels of this many children or more are numbered by two host threads
 * (tree.c, split_level): the copy is bound by memory and the queue's
 * threads sleep meanwhile, so a second thread pays off on long levels. */
#define RT_NUMBER_APART 65536
/* Trees of this many nodes or more have their leaves walked while a queue
 * thread copies perm (pipeline.c, output_and_perm); for a smaller one the
 * round trip to the queue's thread costs more than the walk. */
#define RT_WALK_MEANWHILE 65536

/* On a CPU device, batches of up to this many rays are built on the host
 * (rt_host_build, contract.h): each device launch and wait costs more than
 * such a batch's work. In process the host wins further, but in raytreed
 * the daemon's own thread shares the cores, which sets the limit. */
#define RT_HOST_MAX 512
/* Batches of up to this many rays go from classify to the keys with no
 * wait for the host (pipeline.c), their launches costing about as much as
 * their work; longer ones wait, so that the two phases are timed apart
 * and the keys may count the first sort's digits (rt_plan_first_sort). */
#define RT_OVERLAP_MAX 32768

#endif
