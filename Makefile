# Two commands on a fresh machine: `make run` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
DB     ?= var/tableside.db
STAMP  := $(VENV)/.installed

.PHONY: run test bench system-deps clean

# Re-install whenever the declared or locked dependencies change.
$(STAMP): pyproject.toml requirements.lock
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c requirements.lock -e '.[test,bench]'
	touch $@

run: $(STAMP)
	mkdir -p $(dir $(DB))
	$(BIN)/tableside migrate --db $(DB)
	$(BIN)/tableside serve --sim --db $(DB)

# Debian packages the tests use: chromium for the browser tests (Playwright cannot download its
# own here) and iproute2's `ss` to inspect socket buffers in the WebSocket tests.
SYSTEM_DEPS := chromium:chromium ss:iproute2
system-deps:
	@missing=""; for dep in $(SYSTEM_DEPS); do \
	  command -v $${dep%%:*} >/dev/null 2>&1 || missing="$$missing $${dep##*:}"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; fi

test: $(STAMP) system-deps
	$(BIN)/pytest -q

bench: $(STAMP)
	@for b in bench/*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) var .pytest_cache .hypothesis test-artifacts
