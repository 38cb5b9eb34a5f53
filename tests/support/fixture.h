/* The tests' engine fixture (fixture.c). */
#ifndef RT_TEST_FIXTURE_H
#define RT_TEST_FIXTURE_H

/* Opens the engine on $RAYTREE_DEVICE (default: first GPU, else first
 * device) for a test, or prints why not and returns NULL. */
struct rt_engine;
struct rt_engine *rt_test_engine_open(void);
#endif
