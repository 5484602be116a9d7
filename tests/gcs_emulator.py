"""A local folder served as a Google Cloud Storage bucket on 127.0.0.1, for tests of the gs:// paths.

The parts of GCS's JSON API that the readers and writers use: an object's metadata (GET /storage/v1/b/B/o/NAME),
its bytes with or without a Range header (?alt=media, also under /download/), listing by prefix
(GET /storage/v1/b/B/o?prefix=P, with a delimiter as folders, and tensorstore's startOffset/endOffset), uploads
(gcsfs's single-request multipart and resumable ones: a POST, then the chunks to the session it names;
tensorstore's uploadType=media), DELETE, copies (rewriteTo, copyTo) and moves (moveTo: gcsfs's rename). Every
object has a generation, bumped by each write, which the ifGenerationMatch / ifGenerationNotMatch preconditions
that tensorstore's writes and cached reads send are checked against (412 / 304). array_record's C++ reader finds
it through CLOUD_STORAGE_EMULATOR_ENDPOINT, gcsfs (etils.epath's gs://) through STORAGE_EMULATOR_HOST,
tensorstore (orbax's arrays) through TENSORSTORE_GCS_HTTP_URL with a fixed token (GOOGLE_AUTH_TOKEN_FOR_TESTING);
none looks for credentials.

  with gcs_emulator.serve(folder, 'bucket', monkeypatch) as requests:
    ...  # gs://bucket/X is folder/X; `requests` lists (method, path, range) of every request served
"""
import base64
import contextlib
import hashlib
import http.server
import itertools
import json
import os
import re
import tempfile
import threading
import urllib.parse

# gcsfs's extended file system asks a gRPC control plane for the bucket type first: not emulated here. It reads
# this when imported, so it is set before anything imports gcsfs.
os.environ.setdefault('GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT', 'false')


class _Handler(http.server.BaseHTTPRequestHandler):
  protocol_version = 'HTTP/1.1'
  folder, bucket, log, uploads, generations, clock, lock = None, None, None, None, None, None, None

  def log_message(self, *unused):
    pass

  def _send(self, status, body, headers=()):
    self.send_response(status)
    for name, value in headers:
      self.send_header(name, value)
    self.send_header('Content-Length', str(len(body)))
    self.end_headers()
    self.wfile.write(body)

  def _json(self, content, status=200):
    self._send(status, json.dumps(content).encode(), [('Content-Type', 'application/json')])

  def _generation(self, name):
    """The object's generation: 0 for none, 1 for a file that was in the folder before it was served."""
    path = os.path.join(self.folder, name)
    return self.generations.get(name, 1) if os.path.isfile(path) else 0

  def _refused(self, name, query):
    """The status a write's or delete's ifGenerationMatch refuses it with (412), or None."""
    wanted = query.get('ifGenerationMatch', [None])[0]
    return 412 if wanted is not None and int(wanted) != self._generation(name) else None

  def _store(self, name, data):
    """Writes object `name` (a new generation); returns its metadata."""
    path = os.path.join(self.folder, name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + '.part', 'wb') as f:
      f.write(data)
    os.replace(path + '.part', path)
    self.generations[name] = next(self.clock)  # never one an earlier object of the name had, as on GCS
    return self._metadata(name, path)

  def _metadata(self, name, path):
    with open(path, 'rb') as f:
      data = f.read()
    return {'kind': 'storage#object', 'bucket': self.bucket, 'name': name, 'size': str(len(data)),
            'generation': str(self._generation(name)), 'metageneration': '1',
            'contentType': 'application/octet-stream',
            'md5Hash': base64.b64encode(hashlib.md5(data).digest()).decode(),
            'updated': '2026-01-01T00:00:00.000Z', 'timeCreated': '2026-01-01T00:00:00.000Z'}

  def do_GET(self):  # pylint: disable=invalid-name
    url = urllib.parse.urlparse(self.path)
    query = urllib.parse.parse_qs(url.query)
    self.log.append(('GET', self.path, self.headers.get('Range')))
    match = re.fullmatch(r'(?:/download)?/storage/v1/b/([^/]+)/o(?:/(.+))?', url.path)
    if not match or match.group(1) != self.bucket:
      return self._json({'error': {'code': 404, 'message': 'no such bucket'}}, 404)
    if match.group(2) is None:  # a listing
      prefix, start, end = (query.get(key, [''])[0] for key in ('prefix', 'startOffset', 'endOffset'))
      delimiter = query.get('delimiter', [''])[0]
      items, prefixes = [], set()
      for top, _, files in os.walk(self.folder):
        for file in files:
          name = os.path.relpath(os.path.join(top, file), self.folder)
          if not name.startswith(prefix) or name < start or (end and name >= end) or name.endswith('.part'):
            continue
          if delimiter and delimiter in name[len(prefix):]:  # below a "folder": listed as its prefix once
            prefixes.add(prefix + name[len(prefix):].split(delimiter)[0] + delimiter)
          else:
            items.append(self._metadata(name, os.path.join(top, file)))
      return self._json({'kind': 'storage#objects', 'items': sorted(items, key=lambda item: item['name']),
                         'prefixes': sorted(prefixes)})
    name = urllib.parse.unquote(match.group(2))
    path = os.path.join(self.folder, name)
    if not os.path.isfile(path):
      return self._json({'error': {'code': 404, 'message': f'no object {name}'}}, 404)
    generation = self._generation(name)
    if query.get('ifGenerationNotMatch', [None])[0] == str(generation):
      return self._send(304, b'', [('x-goog-generation', str(generation))])
    if query.get('ifGenerationMatch', [str(generation)])[0] != str(generation):
      return self._json({'error': {'code': 412, 'message': 'precondition failed'}}, 412)
    if query.get('alt') != ['media']:
      return self._json(self._metadata(name, path))
    with open(path, 'rb') as f:
      data = f.read()
    headers = [('x-goog-generation', str(generation)), ('Content-Type', 'application/octet-stream')]
    ranged = re.fullmatch(r'bytes=(\d*)-(\d*)', self.headers.get('Range', '') or '')
    if not ranged:
      return self._send(200, data, headers)
    first, last = ranged.groups()
    if first == '':
      start, end = max(0, len(data) - int(last)), len(data) - 1
    else:
      start, end = int(first), min(len(data) - 1, int(last)) if last else len(data) - 1
    if start >= len(data):
      return self._send(416, b'', [('Content-Range', f'bytes */{len(data)}')])
    return self._send(206, data[start:end + 1], headers + [('Content-Range', f'bytes {start}-{end}/{len(data)}')])


  def do_POST(self):  # pylint: disable=invalid-name
    if self.path.startswith('/resumable/'):  # gcsfs posts the chunks of a resumable upload
      return self.do_PUT()
    url = urllib.parse.urlparse(self.path)
    query = urllib.parse.parse_qs(url.query)
    self.log.append(('POST', self.path, None))
    body = self.rfile.read(int(self.headers.get('Content-Length', 0)))
    copy = re.fullmatch(r'/storage/v1/b/([^/]+)/o/(.+)/(?:rewriteTo|copyTo)/b/([^/]+)/o/(.+)', url.path)
    if copy:
      return self._copy(*(urllib.parse.unquote(part) for part in copy.groups()), query)
    move = re.fullmatch(r'/storage/v1/b/([^/]+)/o/(.+)/moveTo/o/(.+)', url.path)
    if move:
      bucket, name, to_name = (urllib.parse.unquote(part) for part in move.groups())
      return self._copy(bucket, name, bucket, to_name, query, move=True)
    match = re.fullmatch(r'/upload/storage/v1/b/([^/]+)/o', url.path)
    if not match or match.group(1) != self.bucket:
      return self._json({'error': {'code': 404, 'message': 'no such bucket'}}, 404)
    if query.get('uploadType') == ['media']:  # tensorstore: the bytes are the body, the name in the query
      name = query['name'][0]
      with self.lock:
        if (status := self._refused(name, query)) is not None:
          return self._json({'error': {'code': status, 'message': 'precondition failed'}}, status)
        return self._json(self._store(name, body))
    if query.get('uploadType') == ['resumable']:
      name = query['name'][0] if 'name' in query else json.loads(body)['name']
      session = f'{len(self.uploads)}'
      self.uploads[session] = (name, bytearray())
      host = self.headers['Host']
      return self._send(200, b'', [('Location', f'http://{host}/resumable/{session}')])
    boundary = re.search(r'boundary="?([^";]+)"?', self.headers['Content-Type']).group(1).encode()
    parts = body.split(b'--' + boundary)
    metadata = json.loads(parts[1].split(b'\n\n', 1)[1])
    data = parts[2].split(b'\n\n', 1)[1][:-1]  # the part ends with the newline before the closing boundary
    with self.lock:
      return self._json(self._store(metadata['name'], data))

  def _copy(self, bucket, name, to_bucket, to_name, query, move=False):
    """rewriteTo / copyTo: object `name` copied to `to_name`; moveTo (gcsfs's rename): moved there."""
    source = os.path.join(self.folder, name)
    if bucket != self.bucket or to_bucket != self.bucket or not os.path.isfile(source):
      return self._json({'error': {'code': 404, 'message': f'no object {name}'}}, 404)
    with open(source, 'rb') as f:
      data = f.read()
    with self.lock:
      if (status := self._refused(to_name, query)) is not None:
        return self._json({'error': {'code': status, 'message': 'precondition failed'}}, status)
      metadata = self._store(to_name, data)
      if move:
        os.remove(source)
        self.generations.pop(name, None)
    if '/rewriteTo/' in self.path:
      return self._json({'kind': 'storage#rewriteResponse', 'done': True, 'totalBytesRewritten': metadata['size'],
                         'objectSize': metadata['size'], 'resource': metadata})
    return self._json(metadata)

  def do_PUT(self):  # pylint: disable=invalid-name
    """A chunk of a resumable upload: Content-Range 'bytes a-b/total' (total '*' while more follow)."""
    self.log.append(('PUT', self.path, None))
    session = self.path.rsplit('/', 1)[-1].split('?')[0]
    name, data = self.uploads[session]
    data += self.rfile.read(int(self.headers.get('Content-Length', 0)))
    total = (self.headers.get('Content-Range') or '').rsplit('/', 1)[-1]
    if total == '*' or (total.isdigit() and len(data) < int(total)):
      return self._send(308, b'', [('Range', f'bytes=0-{len(data) - 1}')] if data else [])
    del self.uploads[session]
    with self.lock:
      return self._json(self._store(name, bytes(data)))

  def do_DELETE(self):  # pylint: disable=invalid-name
    url = urllib.parse.urlparse(self.path)
    self.log.append(('DELETE', self.path, None))
    match = re.fullmatch(r'/storage/v1/b/([^/]+)/o/(.+)', url.path)
    name = urllib.parse.unquote(match.group(2)) if match else ''
    path = os.path.join(self.folder, name)
    if not match or match.group(1) != self.bucket or not os.path.isfile(path):
      return self._json({'error': {'code': 404, 'message': 'no such object'}}, 404)
    with self.lock:
      if (status := self._refused(name, urllib.parse.parse_qs(url.query))) is not None:
        return self._json({'error': {'code': status, 'message': 'precondition failed'}}, status)
      os.remove(path)
      self.generations.pop(name, None)
    return self._send(204, b'')


@contextlib.contextmanager
def serve(folder, bucket, monkeypatch):
  """Serves `folder` as gs://BUCKET/ on a free loopback port for the duration; yields the request log
  [(method, path, Range header)]."""
  log = []
  handler = type('Handler', (_Handler,), {'folder': str(folder), 'bucket': bucket, 'log': log, 'uploads': {},
                                          'generations': {}, 'clock': itertools.count(2),
                                          'lock': threading.Lock()})
  server = http.server.ThreadingHTTPServer(('127.0.0.1', 0), handler)
  server.handle_error = lambda *unused: None  # a reader that has what it needs may hang up mid-answer
  thread = threading.Thread(target=server.serve_forever, daemon=True)
  thread.start()
  endpoint = f'http://127.0.0.1:{server.server_port}'
  monkeypatch.setenv('CLOUD_STORAGE_EMULATOR_ENDPOINT', endpoint)
  monkeypatch.setenv('STORAGE_EMULATOR_HOST', endpoint)
  monkeypatch.setenv('TENSORSTORE_GCS_HTTP_URL', endpoint)
  monkeypatch.setenv('GOOGLE_AUTH_TOKEN_FOR_TESTING', 'emulator')  # tensorstore then asks for no credentials
  monkeypatch.setenv('NO_GCE_CHECK', 'true')  # never look for a metadata server
  monkeypatch.setenv('FSSPEC_GS_TOKEN', 'anon')  # gcsfs in child processes (fsspec reads it when imported)
  scratch = f'{folder}.tmp'  # the local mirrors and uploads of the test stay beside its bucket
  os.makedirs(scratch, exist_ok=True)
  monkeypatch.setenv('TMPDIR', scratch)
  monkeypatch.setattr(tempfile, 'tempdir', scratch)
  try:
    import fsspec  # pylint: disable=import-outside-toplevel
    monkeypatch.setattr(fsspec.config, 'conf', {**fsspec.config.conf, 'gs': {'token': 'anon'}})
    fsspec.filesystem('gs').clear_instance_cache()
    yield log
  finally:
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)
