# crashcast image: one image, three roles (api, worker, up) chosen by the command.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends ffmpeg libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY service service
COPY workers workers
COPY api api
COPY crashcast crashcast
RUN pip install --no-cache-dir .
ENV CRASHCAST_DATA_DIR=/data
VOLUME /data
EXPOSE 8000
ENTRYPOINT ["crashcast"]
CMD ["up", "--port", "8000", "--data-dir", "/data"]
