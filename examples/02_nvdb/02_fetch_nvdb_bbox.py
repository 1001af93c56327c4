"""Fetch one NVDB bounding box: `geoloc.nvdb.NvdbClient` against a local stand-in for NVDB API Les.

The client fetches the signs in one kartutsnitt, as it would from the real V4 API.

A tiny stdlib HTTP server on 127.0.0.1 (a free port) answers `GET /vegobjekter/api/v4/vegobjekter/96` with the
stored real V4 page of Skiltplater (Utsira, geometries in srid 4326) from ../shared/reference/nvdb/ and, asked for
the next cursor, the stored end page (no objects); it ignores the box. Nothing leaves the machine.

    .venv/bin/python examples/02_nvdb/02_fetch_nvdb_bbox.py
"""

import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from geoloc.nvdb import NvdbClient

NVDB = Path(__file__).resolve().parents[3] / "shared/reference/nvdb"
FIRST = (NVDB / "v4_vegobjekter_96_kommune1151_srid4326_page1.json").read_bytes()
END = (NVDB / "v4_vegobjekter_96_kommune1151_page2_end.json").read_bytes()
BOX_UTM33 = (-76000.0, 6615000.0, -72000.0, 6621000.0)  # minE, minN, maxE, maxN (m) around Utsira


class StoredPages(BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 (http.server's naming)
        url = urlsplit(self.path)
        self.server.seen.append(url.query)
        if url.path != "/vegobjekter/api/v4/vegobjekter/96":
            return self.send_error(404)
        body = END if "start" in parse_qs(url.query) else FIRST  # the end page follows the first page's cursor
        self.send_response(200)
        self.send_header("Content-Type", "application/json;charset=utf-8")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format, *args):  # quiet
        pass


def main() -> None:
    server = ThreadingHTTPServer(("127.0.0.1", 0), StoredPages)
    server.seen = []
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        client = NvdbClient(f"http://127.0.0.1:{server.server_address[1]}", max_retries=0, timeout_s=10.0)
        objects = client.fetch_objects(96, kartutsnitt=BOX_UTM33)
    finally:
        server.shutdown()
        server.server_close()
    print(f"first request: ?{server.seen[0]}")
    print(f"requests: {len(server.seen)}")
    print(f"objects: {len(objects)}")
    print(f"first object: id {objects[0]['id']}, {objects[0]['geometri']['wkt']}")


if __name__ == "__main__":
    main()
