.PHONY: install demo test test-fast test-slow lint
install:
	bash scripts/install.sh
demo:
	bash scripts/demo.sh
test:
	bash scripts/test.sh
test-fast:
	bash scripts/test.sh -m 'not process and not slow'
test-slow:
	bash scripts/test.sh -m slow
lint:
	.venv/bin/ruff check . && .venv/bin/ruff format --check .
