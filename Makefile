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
WARN    := -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes
OPT     ?= -O2
DEBUG   ?= -g
# Exactness: no FMA contraction on the host either (docs/ALGORITHM.md).
EXACT   := -ffp-contract=off -fno-fast-math
CFLAGS_ALL = -std=c11 -D_GNU_SOURCE $(WARN) $(OPT) $(DEBUG) $(EXACT) \
	-Iserver -Itests -Iclient -I$(BUILD)/proto -MMD -MP $(CFLAGS)
LDLIBS  := -lOpenCL -lm -lpthread

export POCL_CACHE_DIR ?= $(abspath $(BUILD))/pocl-cache

ENGINE_SRC := server/rt_error.c server/contract.c server/reference.c \
	server/device.c server/build.c
# The program's kernels, in the order they are concatenated (common first).
KERNELS := kernels/common.cl kernels/classify.cl kernels/bounds.cl \
	kernels/keys.cl kernels/sort.cl kernels/tree.cl kernels/node_bounds.cl
ENGINE_OBJ := $(ENGINE_SRC:%.c=$(BUILD)/%.o) $(BUILD)/kernels_embedded.o
SERVER_SRC := server/frame.c server/proto_io.c server/stats.c server/queue.c \
	server/conn.c server/loop.c server/log.c
SERVER_OBJ := $(SERVER_SRC:%.c=$(BUILD)/%.o) $(BUILD)/proto/raytree.pb-c.o
TEST_LIB_OBJ := $(BUILD)/tests/rays.o $(BUILD)/tests/fixture.o
TESTS := test_contract test_reference test_engine test_sort test_daemon
TEST_BIN := $(TESTS:%=$(BUILD)/%)
TOOLS := $(BUILD)/raytree-classify $(BUILD)/bench_engine $(BUILD)/bench_daemon \
	$(BUILD)/raytreed \
	$(BUILD)/raytree-example $(BUILD)/raytree-load $(BUILD)/raytree-reference \
	$(BUILD)/raytree-ping $(BUILD)/raytree-ao

.PHONY: all deps run test pytest check install warm-cache bench-ao asan test-asan asan-build bench clean fuzz fuzz-build
all: $(BUILD)/libraytree_engine.a $(BUILD)/libraytree_client.a $(TEST_BIN) $(TOOLS)

deps:
	@sh scripts/install-deps.sh

$(BUILD)/%.o: %.c
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS_ALL) -c $< -o $@

# Generated protobuf-c sources are build outputs, never edited.
$(BUILD)/proto/%.pb-c.c $(BUILD)/proto/%.pb-c.h: proto/%.proto
	@mkdir -p $(BUILD)/proto
	protoc-c --proto_path=proto --c_out=$(BUILD)/proto $<

$(BUILD)/proto/raytree.pb-c.o: $(BUILD)/proto/raytree.pb-c.c
	$(CC) $(CFLAGS_ALL) -Wno-unused-parameter -c $< -o $@

# Everything that includes the generated header waits for it.
$(SERVER_OBJ) $(BUILD)/server/main.o: | $(BUILD)/proto/raytree.pb-c.h

# The C client: no OpenCL, no libuv; renderers link it with -lprotobuf-c.
CLIENT_OBJ := $(BUILD)/client/raytree_client.o $(BUILD)/server/frame.o \
	$(BUILD)/server/rt_error.o $(BUILD)/server/contract.o \
	$(BUILD)/proto/raytree.pb-c.o
$(BUILD)/client/raytree_client.o: | $(BUILD)/proto/raytree.pb-c.h

$(BUILD)/libraytree_client.a: $(CLIENT_OBJ)
	$(AR) rcs $@ $^

$(BUILD)/client/example.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/raytree-example: $(BUILD)/client/example.o $(BUILD)/libraytree_client.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lprotobuf-c -lm

# The load harness of SPEC section 11, on the C client.
$(BUILD)/client/load.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/raytree-load: $(BUILD)/client/load.o $(BUILD)/client/check.o \
		$(BUILD)/tests/rays.o $(BUILD)/libraytree_client.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lprotobuf-c -lpthread -lm

# The reference builder behind a file, for tests in other languages.
$(BUILD)/tests/reference_main.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/raytree-reference: $(BUILD)/tests/reference_main.o \
		$(BUILD)/libraytree_server.a $(BUILD)/libraytree_engine.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lprotobuf-c $(LDLIBS)

$(BUILD)/client/ping.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/raytree-ping: $(BUILD)/client/ping.o $(BUILD)/libraytree_client.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lprotobuf-c -lm

# The ambient-occlusion demo through Embree 3 (client/examples/ao).
$(BUILD)/client/examples/ao/ao.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/raytree-ao: $(BUILD)/client/examples/ao/ao.o $(BUILD)/libraytree_client.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lembree3 -lz -lprotobuf-c -lm

$(BUILD)/libraytree_server.a: $(SERVER_OBJ)
	$(AR) rcs $@ $^

$(BUILD)/raytreed: $(BUILD)/server/main.o $(BUILD)/libraytree_server.a $(BUILD)/libraytree_engine.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -luv -lprotobuf-c $(LDLIBS)

$(BUILD)/kernels_embedded.c: $(KERNELS) scripts/embed_kernels.sh
	@mkdir -p $(dir $@)
	sh scripts/embed_kernels.sh $@ $(KERNELS)

$(BUILD)/kernels_embedded.o: $(BUILD)/kernels_embedded.c
	$(CC) $(CFLAGS_ALL) -c $< -o $@

$(BUILD)/libraytree_engine.a: $(ENGINE_OBJ)
	$(AR) rcs $@ $^

$(BUILD)/test_%: $(BUILD)/tests/test_%.o $(TEST_LIB_OBJ) $(BUILD)/libraytree_engine.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ -lcmocka $(LDLIBS)

# The integration test drives the daemon beside it with the C client.
$(BUILD)/tests/test_daemon.o $(BUILD)/tests/daemon.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/test_daemon: $(BUILD)/tests/test_daemon.o $(BUILD)/tests/daemon.o \
		$(BUILD)/client/check.o \
		$(TEST_LIB_OBJ) $(BUILD)/libraytree_client.a $(BUILD)/libraytree_engine.a \
		| $(BUILD)/raytreed $(BUILD)/raytree-load
	$(CC) $(CFLAGS_ALL) $(filter-out $(BUILD)/raytreed $(BUILD)/raytree-load,$^) \
		-o $@ -lcmocka -lprotobuf-c $(LDLIBS)

$(BUILD)/raytree-classify: $(BUILD)/tests/classify_main.o $(TEST_LIB_OBJ) $(BUILD)/libraytree_engine.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ $(LDLIBS)

$(BUILD)/bench_engine: $(BUILD)/tests/bench_engine.o $(TEST_LIB_OBJ) $(BUILD)/libraytree_engine.a
	$(CC) $(CFLAGS_ALL) $^ -o $@ $(LDLIBS)

$(BUILD)/tests/bench_daemon.o: | $(BUILD)/proto/raytree.pb-c.h
$(BUILD)/bench_daemon: $(BUILD)/tests/bench_daemon.o $(BUILD)/tests/daemon.o \
		$(TEST_LIB_OBJ) $(BUILD)/libraytree_client.a $(BUILD)/libraytree_engine.a \
		| $(BUILD)/raytreed $(BUILD)/raytree-load
	$(CC) $(CFLAGS_ALL) $(filter-out $(BUILD)/raytreed $(BUILD)/raytree-load,$^) \
		-o $@ -lprotobuf-c $(LDLIBS)

# The main job: the daemon, and the example client on a default batch.
run: deps all
	@BUILD=$(BUILD) sh scripts/run-demo.sh

# The same tests built with AddressSanitizer and UBSan. Leak checks are off:
# the OpenCL runtime keeps allocations to process exit.
ASAN_BIN := $(TESTS:%=build/asan/%)
SAN_FLAGS := -fsanitize=address,undefined -fno-omit-frame-pointer \
	-fno-sanitize-recover=all
export ASAN_OPTIONS ?= detect_leaks=0

asan-build:
	@$(MAKE) --no-print-directory BUILD=build/asan OPT=-O1 \
		CFLAGS="$(SAN_FLAGS)" $(ASAN_BIN)

# The Python client in a virtualenv of its own, with pytest and matplotlib
# (for the --plot test); reinstalled when its sources change.
PY ?= python3
VENV := $(BUILD)/venv
PY_SRC := client/python/pyproject.toml client/python/setup.py \
	$(wildcard client/python/raytree/*.py) proto/raytree.proto
$(VENV)/.installed: $(PY_SRC)
	@test -x $(VENV)/bin/pip || $(PY) -m venv $(VENV)
	@$(VENV)/bin/pip install -q --disable-pip-version-check \
		"./client/python[plot]" pytest
	@touch $@

pytest: deps all $(VENV)/.installed
	RAYTREE_BUILD=$(abspath $(BUILD)) $(VENV)/bin/python -m pytest -q \
		-p no:cacheprovider client/python/tests

check: test
test: deps
	@$(MAKE) --no-print-directory all asan-build fuzz-build $(VENV)/.installed
	@$(MAKE) --no-print-directory fuzz FUZZ_TIME=5 >$(BUILD)/fuzz.log 2>&1 || \
		{ tail -40 $(BUILD)/fuzz.log; echo "fuzz: the decoder fuzzer failed"; exit 1; }
	@echo "fuzz: 5 s of the decoder fuzzer, no crash"
	@RAYTREE_BUILD=$(abspath $(BUILD)) \
		PYTEST="$(VENV)/bin/python -m pytest -q -p no:cacheprovider client/python/tests" \
		BUILD=$(BUILD) sh tests/run_tests.sh $(TEST_BIN) $(ASAN_BIN) \
		tests/test_install.sh tests/test_haproxy.sh

asan test-asan: deps asan-build
	@sh tests/run_tests.sh $(ASAN_BIN)

bench: deps all
	@python3 -c "import matplotlib" 2>/dev/null || pip install -q matplotlib
	@mkdir -p docs/bench
	$(BUILD)/bench_engine --out docs/bench
	python3 tests/bench_plot.py docs/bench/error.json docs/bench/error.png
	$(BUILD)/bench_daemon --out docs/bench

# make install [PREFIX=/usr/local] [DESTDIR=]: the daemon and tools, the C
# client's headers, library and pkg-config file, the kernels (the daemon
# runs the copy built into it; these are for reading and for
# RAYTREE_KERNELS), the systemd unit and the docs.
PREFIX ?= /usr/local
ROOT_DIR := $(DESTDIR)$(PREFIX)
INSTALL_BIN := $(BUILD)/raytreed $(BUILD)/raytree-load $(BUILD)/raytree-ping \
	$(BUILD)/raytree-example
CLIENT_HEADERS := client/raytree_client.h server/engine.h server/rt_error.h

install: all
	install -d $(ROOT_DIR)/bin $(ROOT_DIR)/lib/pkgconfig \
		$(ROOT_DIR)/include/raytree $(ROOT_DIR)/share/raytree/kernels \
		$(ROOT_DIR)/share/doc/raytree $(ROOT_DIR)/lib/systemd/system
	install -m 0755 $(INSTALL_BIN) $(ROOT_DIR)/bin/
	install -m 0644 $(CLIENT_HEADERS) $(ROOT_DIR)/include/raytree/
	install -m 0644 $(BUILD)/libraytree_client.a $(ROOT_DIR)/lib/
	install -m 0644 $(KERNELS) $(ROOT_DIR)/share/raytree/kernels/
	install -m 0644 docs/PROTOCOL.md docs/ALGORITHM.md docs/SCALING.md \
		$(ROOT_DIR)/share/doc/raytree/
	sed 's|@PREFIX@|$(PREFIX)|' client/raytree.pc.in \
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
FUZZ_SRC := tests/fuzz_decode.c server/frame.c server/proto_io.c \
	server/rt_error.c server/contract.c server/stats.c

$(BUILD)/fuzz_decode: $(FUZZ_SRC) $(BUILD)/proto/raytree.pb-c.c \
		$(wildcard server/*.h) | $(BUILD)/proto/raytree.pb-c.h
	$(FUZZ_CC) $(FUZZ_FLAGS) -Iserver -I$(BUILD)/proto $(FUZZ_SRC) \
		$(BUILD)/proto/raytree.pb-c.c -lprotobuf-c -lm -o $@

fuzz-build: $(BUILD)/fuzz_decode

fuzz: $(BUILD)/fuzz_decode
	@mkdir -p $(BUILD)/fuzz-corpus
	ASAN_OPTIONS=detect_leaks=1 $(BUILD)/fuzz_decode -max_total_time=$(FUZZ_TIME) \
		-max_len=4096 -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
		-artifact_prefix=$(BUILD)/ $(BUILD)/fuzz-corpus

# Ambient occlusion through Embree in four orders (docs/bench/ao.md).
bench-ao: deps all
	@python3 -c "import matplotlib" 2>/dev/null || pip install -q matplotlib
	RAYTREE_BUILD=$(BUILD) python3 tests/bench_ao.py docs/bench

clean:
	rm -rf $(BUILD)

.SECONDARY:

-include $(shell find $(BUILD) -name '*.d' 2>/dev/null)
