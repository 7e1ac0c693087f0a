# The two commands of the README: `make demo` and `make test`. Each makes .venv when missing.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install test lint demo bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev,yolo,ray]'
	$(BIN)/pip install -q cython==3.3.2
	-$(BIN)/pip install -q --no-build-isolation fast-slic==0.4.0
	# Another OpenCV wheel removes cv2.saliency silently: end with contrib as the only OpenCV.
	-$(BIN)/pip uninstall -q -y opencv-python opencv-python-headless opencv-contrib-python
	$(BIN)/pip install -q --force-reinstall --no-deps opencv-contrib-python-headless==5.1.0.95
	$(BIN)/python -c "import cv2; cv2.saliency; cv2.ximgproc"
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/dqi demo --out runs/demo

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do echo "== $$f"; $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info .pytest_cache .ruff_cache
