# actnet: `make demo` runs the main job, `make test` runs the tests.
# Both install the environment into .venv first (uv, a fast cached installer), compiled to
# bytecode at install: with PYTHONDONTWRITEBYTECODE set, every `actnet` process would otherwise
# compile each module it imports again (about 4 s per command line here).
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
UV     := $(shell command -v uv 2>/dev/null || echo python3 -m uv)
# The browser viewer (web/, TypeScript + three.js), built into the package (gitignored).
WEB_OUT  := src/actnet/view/static/index.html
WEB_SRC  := $(shell find web/src -type f) web/index.html web/build.mjs web/package.json web/tsconfig.json
WEB_DEPS := web/node_modules/.package-lock.json
# A real Ubi Interact master node for `actnet ubii`'s integration test and bench (Node 14).
UBII_DEPS := tools/ubii-master/node_modules/.package-lock.json

.PHONY: install demo test bench clean

install: $(STAMP) $(WEB_OUT)

$(STAMP): pyproject.toml
	@command -v uv >/dev/null 2>&1 || python3 -m uv --version >/dev/null 2>&1 || python3 -m pip install --quiet uv
	$(UV) venv --quiet --allow-existing $(VENV)
	$(UV) pip install --quiet --python $(PY) -e '.[dev]'
	@# Bytecode for every installed module (the few third-party files that are not Python 3.11,
	@# such as torch's 3.12 test snippets, are left out: nothing imports them).
	$(PY) -c 'import compileall, sysconfig; compileall.compile_dir(sysconfig.get_paths()["purelib"], quiet=2, workers=0)'
	@touch $(STAMP)

# actnet's own bytecode, before every run: only files changed since the last one compile again.
SRC_BYTECODE := $(PY) -m compileall -q src

demo: $(STAMP) $(WEB_OUT)
	$(SRC_BYTECODE)
	$(VENV)/bin/actnet demo --out out/demo --config configs/demo.toml

# Tests that measure time (real-time pacing, a browser's longest task, late replies) or start
# servers on fixed ports: run in a second pass, one at a time, with the cores to themselves.
SERIAL_TESTS := tests/test_serve_load.py tests/test_serve_ray.py tests/test_view_browser.py tests/test_site_browser.py tests/test_view_server.py tests/test_ubii.py

test: $(STAMP) $(WEB_OUT) $(UBII_DEPS)
	$(SRC_BYTECODE)
	cd web && npm test --silent
	@# One worker per core (at most 4), each test file on one worker (its module fixtures are built
	@# once); then, alone, the files whose tests pace real time or wait on other processes.
	$(PY) -m pytest -q -n auto --maxprocesses 4 --dist loadfile $(addprefix --ignore=,$(SERIAL_TESTS))
	$(PY) -m pytest -q $(SERIAL_TESTS)

bench: $(STAMP) $(UBII_DEPS)
	$(SRC_BYTECODE)
	$(PY) bench/sim_speed.py
	$(PY) bench/policy_speed.py
	$(PY) bench/record_speed.py
	$(PY) bench/train_speed.py
	$(PY) bench/serve_latency.py
	$(PY) bench/ubii_latency.py
	$(PY) bench/serve_start.py
	$(PY) bench/page_loop.py

clean:
	rm -rf $(VENV) build src/*.egg-info .pytest_cache

# The viewer page: npm ci (from web/package-lock.json), then the esbuild bundle.
.PHONY: web clean-web
web: $(WEB_OUT)

$(WEB_DEPS): web/package-lock.json
	cd web && npm ci --no-audit --no-fund --loglevel=error
	@touch $@

$(WEB_OUT): $(WEB_DEPS) $(WEB_SRC)
	cd web && npm run --silent build

clean: clean-web
clean-web:
	rm -rf web/node_modules web/build src/actnet/view/static

# The Ubi master: npm ci from tools/ubii-master/package-lock.json. --ignore-scripts: zeromq@5
# ships prebuilt binaries, and the backend's optional TensorFlow add-ons (which would download
# libtensorflow) are not used by tools/ubii-master/launch.js.
.PHONY: ubii-master ubii-messages clean-ubii
ubii-master: $(UBII_DEPS)

$(UBII_DEPS): tools/ubii-master/package-lock.json
	cd tools/ubii-master && npm ci --ignore-scripts --no-audit --no-fund --loglevel=error
	@touch $@

# Recompile the shipped Ubi message descriptors from the master's .proto files (grpcio-tools).
ubii-messages: $(STAMP) $(UBII_DEPS)
	$(PY) -m actnet.ubii.messages tools/ubii-master/node_modules/@tum-far/ubii-msg-formats/src

clean: clean-ubii
clean-ubii:
	rm -rf tools/ubii-master/node_modules
