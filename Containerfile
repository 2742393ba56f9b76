# Muscle Lab in a container: `podman build -t muscle-lab --build-arg MUSCLE_LAB_GIT_COMMIT=$(git rev-parse HEAD) .`
# then `podman run -p 127.0.0.1:8080:8080 -v muscle-lab-data:/data muscle-lab` (README: "In a container").
# Multi-stage: the toolchain and npm stay in the build stage; the image holds two binaries.

FROM docker.io/library/rust:1.94-bookworm AS build
# The console's npm library (uPlot, pinned by web/package-lock.json) is installed by the build.
RUN apt-get update && apt-get install -y --no-install-recommends npm && rm -rf /var/lib/apt/lists/*
# No .git in the build context: the commit comes in as a build argument (else "unknown").
ARG MUSCLE_LAB_GIT_COMMIT=unknown
ENV MUSCLE_LAB_GIT_COMMIT=${MUSCLE_LAB_GIT_COMMIT}
WORKDIR /src
COPY . .
RUN cargo install --locked --path server --root /out && cargo install --locked --path rt-core --root /out

FROM docker.io/library/debian:bookworm-slim
RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin muscle-lab \
 && mkdir -m 0700 /data && chown muscle-lab:muscle-lab /data
COPY --from=build /out/bin/muscle-lab /out/bin/rt-core /usr/local/bin/
USER muscle-lab
# The archive, sessions, core sockets and core.token: keep them in a volume.
VOLUME /data
EXPOSE 8080
# Inside the container the server must listen on all interfaces; publish the port on the host's
# loopback (as above), or give --tls-cert/--tls-key and --public-url instead of --insecure-http.
ENTRYPOINT ["muscle-lab", "--data-dir", "/data"]
CMD ["--bind", "0.0.0.0:8080", "--insecure-http"]
