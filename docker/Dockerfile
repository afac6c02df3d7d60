# hairlook render worker: Debian 12 with lavapipe from bookworm-backports (ray tracing on the CPU) and the
# renderer built from this repository. On an NVIDIA host, run with the NVIDIA container toolkit and
# NVIDIA_DRIVER_CAPABILITIES=graphics,compute so the driver's Vulkan ICD is mounted; hairpt then prefers the GPU.
FROM debian:bookworm
WORKDIR /opt/hairlook
COPY scripts/setup_system.sh scripts/setup_system.sh
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends ca-certificates python3 python3-venv \
    && ./scripts/setup_system.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN make build PYTHON_BOOT=python3
ENV HAIRLOOK_HAIRPT=/opt/hairlook/build/hairpt PATH=/opt/hairlook/.venv/bin:$PATH
ENTRYPOINT ["hairlook"]
CMD ["devices"]
