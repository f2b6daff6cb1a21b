# gleam host and node image: `docker compose up` (see docker-compose.yml) or
#   docker build -t gleam . && docker run --rm gleam gleam-node --help
FROM python:3.11-slim

# iproute2 gives `tc` for the optional shaped link (docker/shaped-link.sh); nothing else is needed:
# the OpenCV wheel is the headless one.
RUN apt-get update \
    && apt-get install -y --no-install-recommends iproute2 \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/tmp/numba-cache

WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol ./protocol
COPY gleam_host ./gleam_host
COPY gleam_common ./gleam_common
COPY gleam_node ./gleam_node
COPY gleam_demo ./gleam_demo
# The distribution gleam-light (PyPI's "gleam" is another project), installed from this source tree
# with the embree extra (".[embree]") where it exists: Embree (mesh targets' fast ray casts) has wheels
# for x86-64 only; other architectures (arm64) use gleam's numba BVH instead.
RUN case "$(uname -m)" in x86_64) extra="[embree]" ;; *) extra="" ;; esac \
    && python -m pip install --no-cache-dir ".$extra" && rm -rf /src
# Compile the numba kernels into NUMBA_CACHE_DIR (set above; gleam honours it, and never writes its
# cache into site-packages) now, so no container pays for it at start.
RUN python -m gleam_node.fast_start

COPY docker/shaped-link.sh /usr/local/bin/gleam-shaped-link
RUN chmod 0755 /usr/local/bin/gleam-shaped-link

WORKDIR /work
# The host's ROUTER socket.
EXPOSE 5555
CMD ["gleam-host", "--bind", "tcp://0.0.0.0:5555"]
