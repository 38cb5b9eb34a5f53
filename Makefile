# raytree: build everything into build/ (see README.md).
#
#   make            the engine library, tests and benchmark programs
#   make run        build, start raytreed, classify a default batch with the
#                   example client
#   make test       install missing packages, build, run every test
#   make bench      the engine benchmark; tables in docs/bench/
#   make asan       the tests under AddressSanitizer and UBSan (also test-asan)
#   make fuzz       the decoder fuzzer for FUZZ_TIME seconds

BUILD   ?= build
CC      ?= cc
CXX     ?= c++
WARN    := -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes
OPT     ?= -O2
DEBUG   ?= -g
# Exactness: no FMA contraction on the host either (docs/ALGORITHM.md).
EXACT   := -ffp-contract=off -fno-fast-math
BASE_CFLAGS = -std=c11 -D_GNU_SOURCE $(WARN) $(OPT) $(DEBUG) $(EXACT) -MMD -MP
LDFLAGS ?=
CL_LIBS := -lOpenCL -lm -lpthread
VERSION := $(shell sed -n 's/^\#define RT_VERSION "\(.*\)"/\1/p' include/raytree/version.h)

export POCL_CACHE_DIR ?= $(abspath $(BUILD))/pocl-cache

# The layers (docs/ARCHITECTURE.md):
#   include/raytree  public API: types, errors, the client (installed)
#   proto            schema, framing, codec, shared helpers
#   server/engine    the engine: device, pipeline stages, contract, reference
#   server/daemon    raytreed: loop, connections, dispatch, queue, stats, log
#   client           the C client library, its tools, examples, Python
# Every include names its header from the repository root
# ("proto/codec.h", "server/engine/engine.h"; the generated schema is
# "proto/raytree.pb-c.h" under $(BUILD)), public ones as "raytree/...":
# one set of paths for all, so no two headers can shadow each other, and
# tests/check_layers.sh checks which layer may include which by prefix.
INC := -I. -Iinclude -I$(BUILD)
PROTO_INC  := $(INC)
ENGINE_INC := $(INC)
DAEMON_INC := $(INC)
CLIENT_INC := $(INC)
TEST_INC   := $(INC)
# What the tests that drive a real daemon share (tests/support/).
TEST_SUPPORT := $(BUILD)/tests/support/daemon.o $(BUILD)/tests/support/frames.o \
	$(BUILD)/tests/support/fake.o

PROTO_SRC  := $(wildcard proto/*.c)
ENGINE_SRC := $(wildcard server/engine/*.c)
DAEMON_SRC := $(filter-out server/daemon/main.c,$(wildcard server/daemon/*.c))
# The program's kernels, in the order they are concatenated (common first).
KERNELS := server/engine/layout.h kernels/common.cl kernels/bounds.cl kernels/classify.cl \
	kernels/keys.cl kernels/sort.cl kernels/subtree.cl kernels/tree.cl \
	kernels/node_bounds.cl

PROTO_OBJ  := $(PROTO_SRC:%.c=$(BUILD)/%.o) $(BUILD)/proto/raytree.pb-c.o
ENGINE_OBJ := $(ENGINE_SRC:%.c=$(BUILD)/%.o) $(BUILD)/kernels_embedded.o
DAEMON_OBJ := $(DAEMON_SRC:%.c=$(BUILD)/%.o)
CLIENT_OBJ := $(BUILD)/client/lib/client.o

LIB_PROTO  := $(BUILD)/libraytree_proto.a
LIB_ENGINE := $(BUILD)/libraytree_engine.a
LIB_SERVER := $(BUILD)/libraytree_server.a
LIB_CLIENT := $(BUILD)/libraytree_client.a
# Everything a test may call, in link order.
TEST_LIBS  := $(LIB_SERVER) $(LIB_ENGINE) $(LIB_CLIENT) $(LIB_PROTO)
TEST_LDLIBS := -lcmocka -luv -lprotobuf-c $(CL_LIBS)

TEST_LIB_OBJ := $(BUILD)/client/rays/rays.o $(BUILD)/tests/support/fixture.o
# Every tests/test_*.c is a cmocka program; test_daemon drives the daemon.
TESTS := $(patsubst tests/%.c,%,$(wildcard tests/test_*.c))
# test_trace needs Embree 3 (the tracer's BVH builder and its reference).
ifeq ($(wildcard /usr/include/embree3/rtcore.h),)
TESTS := $(filter-out test_trace,$(TESTS))
endif
TEST_BIN := $(TESTS:%=$(BUILD)/%)

# The Embree demos build where Embree 3 is installed (make test installs it).
HAVE_EMBREE := $(shell test -f /usr/include/embree3/rtcore.h && echo 1)
EMBREE_TOOLS := $(if $(HAVE_EMBREE),$(BUILD)/raytree-ao $(BUILD)/raytree-pt)
# The ray-stream tracer (client/trace, include/raytree/trace.h): Embree
# builds its BVH. Its includes are path-qualified from the repository root.
TRACE_INC := $(INC)
TRACE_OBJ := $(patsubst %.c,$(BUILD)/%.o,$(wildcard client/trace/*.c))
LIB_TRACE := $(if $(HAVE_EMBREE),$(BUILD)/libraytree_trace.a)
TRACE_LDLIBS := -lembree3 -lpthread -lm

TOOLS := $(BUILD)/raytree-classify $(BUILD)/bench_engine $(BUILD)/bench_daemon \
	$(BUILD)/bench_ratio $(BUILD)/bench_ab $(BUILD)/bench_check \
	$(BUILD)/raytreed $(BUILD)/raytree-example $(BUILD)/raytree-load \
	$(BUILD)/raytree-overlap \
	$(BUILD)/raytree-reference $(BUILD)/raytree-ping $(EMBREE_TOOLS)

.PHONY: all deps run test pytest check install warm-cache bench-ao bench-pt asan \
	test-asan asan-build bench clean fuzz fuzz-build fuzz-client layers soak \
	soak-shm
all: $(LIB_ENGINE) $(LIB_CLIENT) $(LIB_SERVER) $(TEST_BIN) $(TOOLS)

all: $(LIB_TRACE)

deps:
	@sh scripts/install-deps.sh

# One compile rule per layer, each with that layer's include paths.
COMPILE = @mkdir -p $(dir $@) && echo "  CC $<" && \
	$(CC) $(BASE_CFLAGS) $(1) $(CFLAGS) -c $< -o $@
$(BUILD)/proto/%.o: proto/%.c | $(BUILD)/proto/raytree.pb-c.h
	$(call COMPILE,$(PROTO_INC))
$(BUILD)/server/engine/%.o: server/engine/%.c
	$(call COMPILE,$(ENGINE_INC))
$(BUILD)/server/daemon/%.o: server/daemon/%.c | $(BUILD)/proto/raytree.pb-c.h
	$(call COMPILE,$(DAEMON_INC))
$(BUILD)/client/%.o: client/%.c | $(BUILD)/proto/raytree.pb-c.h
	$(call COMPILE,$(CLIENT_INC))
$(BUILD)/tests/%.o: tests/%.c | $(BUILD)/proto/raytree.pb-c.h
	$(call COMPILE,$(TEST_INC))
$(BUILD)/client/trace/%.o: client/trace/%.c
	$(call COMPILE,$(TRACE_INC))
$(BUILD)/tests/test_trace.o: tests/test_trace.c
	$(call COMPILE,$(TEST_INC) $(TRACE_INC))

# Generated protobuf-c sources are build outputs, never edited.
$(BUILD)/proto/%.pb-c.c $(BUILD)/proto/%.pb-c.h: proto/%.proto
	@mkdir -p $(BUILD)/proto
	protoc-c --proto_path=proto --c_out=$(BUILD)/proto $<

$(BUILD)/proto/raytree.pb-c.o: $(BUILD)/proto/raytree.pb-c.c
	$(CC) $(BASE_CFLAGS) $(PROTO_INC) -Wno-unused-parameter $(CFLAGS) -c $< -o $@

$(BUILD)/kernels_embedded.c: $(KERNELS) scripts/embed_kernels.sh
	@mkdir -p $(dir $@)
	sh scripts/embed_kernels.sh $@ $(KERNELS)

$(BUILD)/kernels_embedded.o: $(BUILD)/kernels_embedded.c
	$(CC) $(BASE_CFLAGS) $(CFLAGS) -c $< -o $@

# The libraries. The client library carries the protocol layer inside it,
# so a renderer links one archive (and -lprotobuf-c).
$(LIB_PROTO): $(PROTO_OBJ)
	rm -f $@ && $(AR) rcs $@ $^
$(LIB_ENGINE): $(ENGINE_OBJ)
	rm -f $@ && $(AR) rcs $@ $^
$(LIB_SERVER): $(DAEMON_OBJ)
	rm -f $@ && $(AR) rcs $@ $^
# The client library is one object, linked from the client and the
# protocol layer, whose only global symbols are the functions the public
# headers declare (scripts/public_symbols.sh): no internal rt_* and none of
# protobuf-c's raytree__* can clash with a renderer's own.
CLIENT_PUBLIC_HEADERS := include/raytree/client.h include/raytree/tree.h \
	include/raytree/error.h include/raytree/version.h
$(BUILD)/client/public.syms: $(CLIENT_PUBLIC_HEADERS) scripts/public_symbols.sh
	@mkdir -p $(dir $@)
	sh scripts/public_symbols.sh $(CLIENT_PUBLIC_HEADERS) > $@
$(BUILD)/client/libraytree_client.o: $(CLIENT_OBJ) $(PROTO_OBJ) \
		$(BUILD)/client/public.syms
	$(LD) -r -o $@.all $(CLIENT_OBJ) $(PROTO_OBJ)
	objcopy --keep-global-symbols=$(BUILD)/client/public.syms $@.all $@
	rm -f $@.all
$(LIB_CLIENT): $(BUILD)/client/libraytree_client.o
	rm -f $@ && $(AR) rcs $@ $^
# It carries the error helpers (proto/error.c), so it links alone.
# One object too, exporting only the rt_trace_* of its header: its copy
# of proto/error.c stays its own, so it links beside the client library.
$(BUILD)/client/trace/public.syms: include/raytree/trace.h \
		scripts/public_symbols.sh
	@mkdir -p $(dir $@)
	sh scripts/public_symbols.sh include/raytree/trace.h > $@
$(BUILD)/client/trace/libraytree_trace.o: $(TRACE_OBJ) $(BUILD)/proto/error.o \
		$(BUILD)/client/trace/public.syms
	$(LD) -r -o $@.all $(TRACE_OBJ) $(BUILD)/proto/error.o
	objcopy --keep-global-symbols=$(BUILD)/client/trace/public.syms $@.all $@
	rm -f $@.all
$(BUILD)/libraytree_trace.a: $(BUILD)/client/trace/libraytree_trace.o
	rm -f $@ && $(AR) rcs $@ $^

# Objects first, then the archives in their order: an object named after
# the libraries (a rule's extra prerequisites) still finds what it needs.
LINK = $(CC) $(BASE_CFLAGS) $(CFLAGS) $(LDFLAGS) $(filter %.o,$^) \
	$(filter %.a,$^) -o $@

$(BUILD)/raytreed: $(BUILD)/server/daemon/main.o $(LIB_SERVER) $(LIB_ENGINE) \
		$(LIB_PROTO)
	$(LINK) -luv -lprotobuf-c $(CL_LIBS)

# Client tools: the public client library, and of the protocol layer only
# proto/util.h's clock and address parsing (from libraytree_proto.a, since
# the client library exports its public functions alone).
$(BUILD)/raytree-example: $(BUILD)/client/tools/example.o \
		$(BUILD)/client/tools/flags.o $(LIB_CLIENT) $(LIB_PROTO)
	$(LINK) -lprotobuf-c -lm
# Tracing batch k while batch k + 1 is classified, through shared memory.
$(BUILD)/raytree-overlap: $(BUILD)/client/tools/overlap.o \
		$(BUILD)/client/tools/flags.o $(LIB_CLIENT) $(LIB_PROTO)
	$(LINK) -lprotobuf-c -lm
$(BUILD)/raytree-ping: $(BUILD)/client/tools/ping.o \
		$(BUILD)/client/tools/flags.o $(LIB_CLIENT) $(LIB_PROTO)
	$(LINK) -lprotobuf-c -lm
# The load harness (README, Clients).
$(BUILD)/raytree-load: $(BUILD)/client/tools/load.o \
		$(BUILD)/client/tools/flags.o \
		$(BUILD)/client/tools/check.o $(BUILD)/client/rays/rays.o $(LIB_CLIENT) \
		$(LIB_PROTO)
	$(LINK) -lprotobuf-c -lpthread -lm
# What the two Embree demos share: mesh, Morton orders, PNG, sampling.
DEMO_OBJ := $(patsubst %.c,$(BUILD)/%.o,$(wildcard client/examples/common/*.c))
# The ambient-occlusion demo through Embree 3 (client/examples/ao).
$(BUILD)/raytree-ao: $(BUILD)/client/examples/ao/ao.o $(DEMO_OBJ) \
		$(BUILD)/client/tools/flags.o $(LIB_CLIENT) $(LIB_PROTO) $(LIB_TRACE)
	$(LINK) -lembree3 -lz -lprotobuf-c -lm
# The wavefront path tracer through Embree 3 (client/examples/pt).
PT_OBJ := $(patsubst %.c,$(BUILD)/%.o,$(wildcard client/examples/pt/*.c))
$(BUILD)/raytree-pt: $(PT_OBJ) $(DEMO_OBJ) $(BUILD)/client/tools/flags.o \
		$(LIB_CLIENT) $(LIB_PROTO) $(LIB_TRACE)
	$(LINK) -lembree3 -lz -lprotobuf-c -lpthread -lm

# Test programs and benchmarks: any library, one link line.
$(BUILD)/test_%: $(BUILD)/tests/test_%.o $(TEST_LIB_OBJ) $(TEST_LIBS)
	$(LINK) $(TEST_LDLIBS)
# The tracer against Embree, on trees of the reference builder.
$(BUILD)/test_trace: $(BUILD)/tests/test_trace.o $(TEST_LIB_OBJ) \
		$(BUILD)/client/examples/common/mesh.o \
		$(BUILD)/client/examples/common/sample.o \
		$(BUILD)/libraytree_trace.a $(TEST_LIBS)
	$(LINK) $(TRACE_LDLIBS) $(TEST_LDLIBS)
# The integration test drives the daemon and the load harness beside it.
$(BUILD)/test_daemon: $(TEST_SUPPORT) $(BUILD)/client/tools/check.o \
	| $(BUILD)/raytreed $(BUILD)/raytree-load
# The C client's tests end against the real daemon.
$(BUILD)/test_client: $(TEST_SUPPORT) | $(BUILD)/raytreed
# The client API's traps, against the real daemon and a fake one.
$(BUILD)/test_client_api: $(TEST_SUPPORT) | $(BUILD)/raytreed
# The daemon's budgets under clients that do not play fair.
$(BUILD)/test_budgets: $(TEST_SUPPORT) | $(BUILD)/raytreed
# Shared-memory batches through the real daemon.
$(BUILD)/test_shm: $(TEST_SUPPORT) | $(BUILD)/raytreed \
	$(BUILD)/raytree-load $(BUILD)/raytree-overlap
# The engine-side tools: the engine in-process, nothing of tests/.
ENGINE_TOOL_INC := $(INC)
$(BUILD)/client/tools/reference.o $(BUILD)/client/tools/classify.o: \
		$(BUILD)/client/tools/%.o: client/tools/%.c | $(BUILD)/proto/raytree.pb-c.h
	$(call COMPILE,$(ENGINE_TOOL_INC))
$(BUILD)/raytree-reference: $(BUILD)/client/tools/reference.o \
		$(BUILD)/client/tools/flags.o $(LIB_ENGINE) $(LIB_CLIENT) $(LIB_PROTO)
	$(LINK) -lprotobuf-c $(CL_LIBS)
$(BUILD)/raytree-classify: $(BUILD)/client/tools/classify.o \
		$(BUILD)/client/tools/flags.o $(BUILD)/client/rays/rays.o \
		$(LIB_ENGINE) $(LIB_CLIENT) $(LIB_PROTO)
	$(LINK) -lprotobuf-c $(CL_LIBS)
$(BUILD)/bench_engine: $(BUILD)/tests/bench_engine.o $(TEST_LIB_OBJ) $(TEST_LIBS)
	$(LINK) $(TEST_LDLIBS)
$(BUILD)/bench_ratio: $(BUILD)/tests/bench_ratio.o $(TEST_LIB_OBJ) $(TEST_LIBS)
	$(LINK) $(TEST_LDLIBS)
$(BUILD)/bench_ab: $(BUILD)/tests/bench_ab.o $(TEST_LIB_OBJ) $(TEST_LIBS)
	$(LINK) $(TEST_LDLIBS)
# The client's check of every answer against a 1M-ray round trip.
$(BUILD)/bench_check: $(BUILD)/tests/bench_check.o $(TEST_SUPPORT) \
		$(TEST_LIB_OBJ) $(TEST_LIBS) | $(BUILD)/raytreed
	$(LINK) $(TEST_LDLIBS)
$(BUILD)/bench_daemon: $(BUILD)/tests/bench_daemon.o $(TEST_SUPPORT) \
		$(TEST_LIB_OBJ) $(TEST_LIBS) | $(BUILD)/raytreed $(BUILD)/raytree-load
	$(LINK) $(TEST_LDLIBS)

# No file of one layer includes another layer's private header.
layers:
	@sh tests/check_layers.sh

# The main job: the daemon, and the example client on a default batch.
run: deps all
	@BUILD=$(BUILD) sh scripts/run-demo.sh

# The same tests built with AddressSanitizer and UBSan, leak checks on.
# tests/lsan.supp names the only leaks allowed: the OpenCL runtime's, which
# it keeps to process exit.
ASAN_BIN := $(TESTS:%=build/asan/%)
SAN_FLAGS := -fsanitize=address,undefined -fno-omit-frame-pointer \
	-fno-sanitize-recover=all
export ASAN_OPTIONS ?= detect_leaks=1
export LSAN_OPTIONS ?= suppressions=$(abspath tests/lsan.supp):print_suppressions=0

asan-build:
	@$(MAKE) --no-print-directory BUILD=build/asan OPT=-O1 \
		CFLAGS="$(SAN_FLAGS)" $(ASAN_BIN)

# The Python client in a virtualenv of its own, with pytest, matplotlib
# (for the --plot test) and prometheus-client (its OpenMetrics parser). The
# package is built the standard way, `python -m build` (an sdist, then a
# wheel from it), into $(BUILD)/dist, and that wheel is installed: the
# tests import what a user would, from outside the checkout.
PY ?= python3
VENV := $(BUILD)/venv
PY_SRC := client/python/pyproject.toml client/python/setup.py \
	client/python/README.md client/python/raytree/py.typed \
	$(wildcard client/python/raytree/*.py) proto/raytree.proto LICENSE
$(VENV)/.installed: $(PY_SRC)
	@test -x $(VENV)/bin/pip || $(PY) -m venv $(VENV)
	@$(VENV)/bin/pip install -q --disable-pip-version-check build pytest \
		matplotlib numpy protobuf prometheus-client
	@rm -rf $(BUILD)/dist
	@$(VENV)/bin/python -m build -q --outdir $(BUILD)/dist client/python \
		>$(BUILD)/python-build.log 2>&1 || \
		{ tail -30 $(BUILD)/python-build.log; exit 1; }
	@$(VENV)/bin/pip install -q --disable-pip-version-check --no-deps \
		--force-reinstall $(BUILD)/dist/raytree-*.whl
	@touch $@

pytest: deps all $(VENV)/.installed
	RAYTREE_BUILD=$(abspath $(BUILD)) $(VENV)/bin/python -P -m pytest -q \
		-p no:cacheprovider $(abspath client/python/tests)

check: test
test: deps
	@$(MAKE) --no-print-directory all asan-build fuzz-build $(VENV)/.installed
	@$(MAKE) --no-print-directory fuzz FUZZ_TIME=5 >$(BUILD)/fuzz.log 2>&1 || \
		{ tail -40 $(BUILD)/fuzz.log; echo "fuzz: the decoder fuzzer failed"; exit 1; }
	@echo "fuzz: 5 s of the decoder fuzzer, no crash"
	@$(MAKE) --no-print-directory fuzz-client FUZZ_TIME=5 >$(BUILD)/fuzz-client.log 2>&1 || \
		{ tail -40 $(BUILD)/fuzz-client.log; echo "fuzz: the client's fuzzer failed"; exit 1; }
	@echo "fuzz: 5 s of the client's answer fuzzer, no crash"
	@RAYTREE_BUILD=$(abspath $(BUILD)) \
		PYTEST="$(VENV)/bin/python -P -m pytest -q -p no:cacheprovider $(abspath client/python/tests)" \
		BUILD=$(BUILD) sh tests/run_tests.sh tests/check_layers.sh \
		tests/check_func_length.sh \
		$(TEST_BIN) $(ASAN_BIN) tests/test_install.sh tests/test_haproxy.sh \
		tests/test_pt.sh tests/test_ops.sh tests/test_bench_ab.sh \
		tests/test_tools_cli.sh tests/check_docs.sh tests/check_symbols.sh \
		tests/check_format.sh

# make format: every C file as clang-format makes it (.clang-format);
# make test checks it (tests/check_format.sh).
.PHONY: format
format:
	@git ls-files '*.c' '*.h' '*.cpp' | xargs clang-format -i

# The code in the docs a user reads compiles and runs against a real
# daemon (tests/check_docs.py); part of make test too.
.PHONY: check-docs
check-docs: deps all $(VENV)/.installed
	@BUILD=$(BUILD) sh tests/check_docs.sh

# make test-docker: both images built, the CPU image's daemon serving this
# machine's clients through its volume (tests/test_docker.sh). With Docker
# where `docker info` answers, else buildah on a debootstrap debian:12.
# Minutes, so not part of make test.
.PHONY: test-docker
test-docker: deps
	@$(MAKE) --no-print-directory $(BUILD)/raytree-ping $(BUILD)/raytree-load \
		$(BUILD)/raytree-example
	@BUILD=$(BUILD) sh tests/test_docker.sh

asan test-asan: deps asan-build
	@sh tests/run_tests.sh $(ASAN_BIN)

# make test-repeat [REPEAT=20] [LOAD=1|N] [REPEAT_TESTS="test_shm ..."]:
# every daemon-facing test, plain and under ASan, REPEAT rounds, with LOAD
# busy processes (1: one per CPU) started and stopped beside them
# (tests/repeat.sh); one summary line. Not part of make test: it hunts for
# tests that fail by chance.
REPEAT ?= 20
LOAD ?= 0
REPEAT_TESTS ?= $(filter test_daemon test_shm test_client test_client_api \
	test_budgets,$(TESTS))
REPEAT_BIN := $(REPEAT_TESTS:%=$(BUILD)/%) $(REPEAT_TESTS:%=build/asan/%)
.PHONY: test-repeat tsan tsan-build
test-repeat: deps
	@$(MAKE) --no-print-directory $(REPEAT_TESTS:%=$(BUILD)/%) asan-build
	@REPEAT=$(REPEAT) LOAD=$(LOAD) OUT=$(BUILD)/repeat \
		sh tests/repeat.sh $(REPEAT_BIN)

# make tsan: ThreadSanitizer over the tests whose threads meet (the loop
# and the device queue's thread, the tree's numbering thread beside the
# queue's) and the raytreed they start, built in build/tsan.
# tests/tsan.supp names only the OpenCL runtime's internals.
TSAN_TESTS := test_queue test_dispatch test_engine test_sort test_daemon \
	test_shm
TSAN_BIN := $(TSAN_TESTS:%=build/tsan/%)
TSAN_FLAGS := -fsanitize=thread -fno-omit-frame-pointer
tsan-build:
	@$(MAKE) --no-print-directory BUILD=build/tsan OPT=-O1 \
		CFLAGS="$(TSAN_FLAGS)" $(TSAN_BIN)
tsan: deps tsan-build
	@TSAN_OPTIONS="suppressions=$(abspath tests/tsan.supp) halt_on_error=0 \
		exitcode=66 second_deadlock_stack=1 history_size=4" \
		sh tests/run_tests.sh $(TSAN_BIN)

# The plots use the virtualenv's matplotlib (Debian's pip will not install
# into the system Python).
bench: deps all $(BUILD)/venv/.installed
	@mkdir -p docs/bench
	$(BUILD)/bench_engine --out docs/bench
	$(BUILD)/venv/bin/python tests/bench_plot.py docs/bench/error.json \
		docs/bench/error.png
	$(BUILD)/bench_daemon --out docs/bench
	$(BUILD)/bench_ratio --out docs/bench --rounds 15
	$(BUILD)/venv/bin/python tests/bench_ratio_plot.py docs/bench/ratio.json \
		docs/bench/ratio.png

# make install [PREFIX=/usr/local] [DESTDIR=]: the daemon and tools, the C
# client's headers, library and pkg-config file, the kernels (the daemon
# runs the copy built into it; these are for reading and for
# RAYTREE_KERNELS), the systemd unit and the docs.
PREFIX ?= /usr/local
ROOT_DIR := $(DESTDIR)$(PREFIX)
INSTALL_BIN := $(BUILD)/raytreed $(BUILD)/raytree-load $(BUILD)/raytree-ping \
	$(BUILD)/raytree-example
PUBLIC_HEADERS := $(wildcard include/raytree/*.h)
# The docs a user reads with no source tree at hand; they refer only to
# each other.
INSTALL_DOCS := README.md docs/TREE.md docs/USING.md docs/PROTOCOL.md \
	docs/ALGORITHM.md docs/ARCHITECTURE.md docs/SCALING.md docs/TRACE.md

install: all
	install -d $(ROOT_DIR)/bin $(ROOT_DIR)/lib/pkgconfig \
		$(ROOT_DIR)/include/raytree $(ROOT_DIR)/share/raytree/kernels \
		$(ROOT_DIR)/share/doc/raytree $(ROOT_DIR)/lib/systemd/system \
		$(ROOT_DIR)/lib/sysusers.d
	install -m 0755 $(INSTALL_BIN) $(ROOT_DIR)/bin/
	install -m 0644 $(PUBLIC_HEADERS) $(ROOT_DIR)/include/raytree/
	printf '/* The C client under its short name. */\n#include "client.h"\n' \
		> $(ROOT_DIR)/include/raytree/raytree_client.h
	printf '/* The C client under its short name, for -I$${includedir}. */\n#include <raytree/client.h>\n' \
		> $(ROOT_DIR)/include/raytree_client.h
	install -m 0644 $(BUILD)/libraytree_client.a $(ROOT_DIR)/lib/
	$(if $(LIB_TRACE),install -m 0644 $(LIB_TRACE) $(ROOT_DIR)/lib/)
	$(if $(LIB_TRACE),sed 's|@PREFIX@|$(PREFIX)|; s|@VERSION@|$(VERSION)|' \
		client/trace/raytree-trace.pc.in > $(ROOT_DIR)/lib/pkgconfig/raytree-trace.pc)
	install -m 0644 $(KERNELS) $(ROOT_DIR)/share/raytree/kernels/
	install -m 0644 $(INSTALL_DOCS) LICENSE $(ROOT_DIR)/share/doc/raytree/
	install -m 0644 proto/raytree.proto $(ROOT_DIR)/share/raytree/
	install -m 0644 deploy/raytree.sysusers $(ROOT_DIR)/lib/sysusers.d/raytree.conf
	sed 's|@PREFIX@|$(PREFIX)|; s|@VERSION@|$(VERSION)|' client/raytree.pc.in \
		> $(ROOT_DIR)/lib/pkgconfig/raytree.pc
	sed 's|@BINDIR@|$(PREFIX)/bin|' deploy/raytreed.service \
		> $(ROOT_DIR)/lib/systemd/system/raytreed.service

# Compiles every kernel into CACHE with the installed daemon (the image
# does this at build time, so containers start warm).
CACHE ?= $(DESTDIR)/var/cache/raytree
warm-cache:
	install -d $(CACHE)
	POCL_CACHE_DIR=$(CACHE) $(ROOT_DIR)/bin/raytreed --warm-cache

# libFuzzer on the frame and message decoder (tests/fuzz_decode.c). `make
# fuzz` runs FUZZ_TIME seconds; `make test` builds it and replays a short
# run, so it keeps building in CI.
FUZZ_CC ?= clang
FUZZ_TIME ?= 30
FUZZ_FLAGS := -g -O1 -fsanitize=fuzzer,address,undefined \
	-fno-sanitize-recover=undefined -fno-omit-frame-pointer
FUZZ_SRC := tests/fuzz_decode.c $(PROTO_SRC) server/daemon/stats.c

$(BUILD)/fuzz_decode: $(FUZZ_SRC) $(BUILD)/proto/raytree.pb-c.c \
		$(wildcard proto/*.h include/raytree/*.h server/daemon/stats.h) \
		| $(BUILD)/proto/raytree.pb-c.h
	$(FUZZ_CC) $(FUZZ_FLAGS) $(WARN) -Wno-unused-parameter $(INC) \
		$(FUZZ_SRC) $(BUILD)/proto/raytree.pb-c.c \
		-lprotobuf-c -lm -o $@

# The C client's answer decoder (tests/fuzz_client.c): `make fuzz-client`
# runs FUZZ_TIME seconds from the seeds in tests/corpus/client.
FUZZ_CLIENT_SRC := tests/fuzz_client.c client/lib/client.c $(PROTO_SRC)

$(BUILD)/fuzz_client: $(FUZZ_CLIENT_SRC) $(BUILD)/proto/raytree.pb-c.c \
		$(wildcard proto/*.h include/raytree/*.h) \
		| $(BUILD)/proto/raytree.pb-c.h
	$(FUZZ_CC) -std=c11 -D_GNU_SOURCE $(FUZZ_FLAGS) $(WARN) \
		-Wno-unused-parameter $(INC) $(FUZZ_CLIENT_SRC) \
		$(BUILD)/proto/raytree.pb-c.c -lprotobuf-c -lm -o $@

fuzz-build: $(BUILD)/fuzz_decode $(BUILD)/fuzz_client

fuzz-client: $(BUILD)/fuzz_client
	@mkdir -p $(BUILD)/fuzz-client-corpus
	ASAN_OPTIONS=detect_leaks=1 $(BUILD)/fuzz_client -max_total_time=$(FUZZ_TIME) \
		-max_len=16384 -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
		-artifact_prefix=$(BUILD)/client- $(BUILD)/fuzz-client-corpus \
		tests/corpus/client

fuzz: $(BUILD)/fuzz_decode
	@mkdir -p $(BUILD)/fuzz-corpus
	ASAN_OPTIONS=detect_leaks=1 $(BUILD)/fuzz_decode -max_total_time=$(FUZZ_TIME) \
		-max_len=4096 -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
		-artifact_prefix=$(BUILD)/ $(BUILD)/fuzz-corpus

# make soak [SOAK_TIME=600]: raytreed under mixed load with faults injected
# (tests/soak.py); report and resident-memory plot in $(BUILD)/soak. Not
# part of make test.
SOAK_TIME ?= 600
soak: deps all $(VENV)/.installed
	$(VENV)/bin/python tests/soak.py --build $(BUILD) --seconds $(SOAK_TIME) \
		--out $(BUILD)/soak

# make soak-shm: the shared-memory leak test at full size (10,000 requests,
# 200 clients killed mid-request); make test runs it smaller.
soak-shm: $(BUILD)/test_shm
	RT_SHM_REQUESTS=10000 RT_SHM_KILLS=200 RT_SHM_VERBOSE=1 $(BUILD)/test_shm

# Ambient occlusion through Embree in four orders (docs/bench/ao.md).
bench-ao: deps all
	@python3 -c "import matplotlib" 2>/dev/null || pip install -q matplotlib
	RAYTREE_BUILD=$(BUILD) python3 tests/bench_ao.py docs/bench

# The wavefront path tracer's orders, bounce by bounce (docs/bench/pt.md).
bench-pt: deps all
	@python3 -c "import matplotlib" 2>/dev/null || pip install -q matplotlib
	RAYTREE_BUILD=$(BUILD) python3 tests/bench_pt.py docs/bench

clean:
	rm -rf $(BUILD)

.SECONDARY:

-include $(shell find $(BUILD) -name '*.d' 2>/dev/null)
