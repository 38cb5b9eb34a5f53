/* Raw frames for the tests that speak the protocol byte by byte, as a
 * hostile or hand-written client would (docs/PROTOCOL.md): sending a frame
 * with descriptors, reading one answer whole, registering regions, and the
 * checks every such test makes. */
#ifndef RT_TEST_FRAMES_H
#define RT_TEST_FRAMES_H

#include <stddef.h>
#include <stdint.h>

/* Writes all of buf; 0 or -1. */
int rt_raw_write(int fd, const void *buf, size_t len);

/* Reads exactly len bytes; 0, or -1 when the connection ends first. */
int rt_raw_read_exact(int fd, void *buf, size_t len);

/* Reads one frame; fills *type and the Error code (when an Error) into
 * code; returns 0, or -1 if the connection closed first. */
int rt_raw_read_frame(int fd, unsigned *type, char *code, size_t code_len);

/* 1 when the peer closed fd within timeout_ms (reads hit EOF), else 0. */
int rt_raw_closed(int fd, int timeout_ms);

/* Sends len bytes in one sendmsg, with n_fds descriptors (SCM_RIGHTS);
 * 0, or -1 when not all went. */
int rt_raw_send_bytes(int sock, const void *bytes, size_t len, const int *fds,
                      int n_fds);

/* Sends one frame of type with meta and no data section, passing n_fds
 * descriptors with its bytes (SCM_RIGHTS); 0 or -1. */
int rt_raw_send(int sock, unsigned type, uint32_t id, const void *meta,
                size_t meta_len, const int *fds, int n_fds);

/* One answer, read whole: its type and request id; an Error's code and
 * message; a Region's id and size; the size of a data section (read past:
 * an inline BUILD_RESPONSE's). */
typedef struct {
  unsigned type;
  uint32_t request_id;
  char code[32];
  char msg[600];
  uint32_t region;
  uint64_t size;
  uint64_t data_len;
} rt_raw_answer_t;

/* Reads one answer into *a; 0, or -1 when the connection ends first or
 * the frame does not decode. */
int rt_raw_read_answer(int sock, rt_raw_answer_t *a);

/* Sends a REGISTER_REGION with the given descriptors and, when size is
 * not 0, that size in its meta; the answer. Fails the test if the
 * connection breaks. */
rt_raw_answer_t rt_raw_register(int sock, const int *fds, int n_fds,
                                uint64_t size);

/* Unregisters region; the answer (a REGION, or an Error). */
rt_raw_answer_t rt_raw_unregister(int sock, uint32_t region);

/* Fails the test unless a is an Error of code whose message holds text. */
void rt_expect_error(rt_raw_answer_t a, const char *code, const char *text);

/* Fails the test unless a Ping on sock gets its Pong. */
void rt_expect_alive(int sock);

#endif
