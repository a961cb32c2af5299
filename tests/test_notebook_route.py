"""The notebook route: JupyterLab opens a chapter as a paired, MyST-rendered notebook and runs it.

Starts ``jupyter lab`` on a free localhost port with a copy of chapter 1 and the repo's
``jupytext.toml``, then, through the server's own REST and websocket APIs (what the
browser uses): opens ``chapters/01_rotations.md`` as a notebook (jupytext), checks that
the page ships the jupyterlab-myst extension, executes every code cell in a kernel
(``APR_BUDGET=smoke``), saves the notebook and finds the paired ``.ipynb`` beside the
``.md``, and shuts the server down.
"""

import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOKEN = uuid.uuid4().hex
CHAPTER = "chapters/01_rotations.md"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, root: Path):
        self.port = free_port()
        self.base = f"127.0.0.1:{self.port}"
        env = dict(os.environ, APR_BUDGET="smoke", JUPYTER_RUNTIME_DIR=str(root / ".runtime"))
        bin_dir = Path(sys.executable).parent
        env["PATH"] = os.pathsep.join([str(bin_dir), env.get("PATH", "")])
        self.log = open(root / "server.log", "w")
        self.proc = subprocess.Popen(
            [str(bin_dir / "jupyter"), "lab", "--no-browser", "--ip=127.0.0.1", f"--port={self.port}",
             "--port-retries=0", f"--IdentityProvider.token={TOKEN}", f"--ServerApp.root_dir={root}",
             "--allow-root", "--LabApp.extension_manager=readonly",  # no PyPI queries, no update checks
             "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate"],
            env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)

    def request(self, path: str, method: str = "GET", body=None, timeout: float = 60):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(f"http://{self.base}{path}", data=data, method=method,
                                     headers={"Authorization": f"token {TOKEN}", "Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=timeout) as r:
            text = r.read().decode()
        return json.loads(text) if text and text.lstrip()[:1] in "{[" else text

    def wait_ready(self, timeout: float = 120):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"jupyter lab exited with {self.proc.returncode}")
            try:
                return self.request("/api/status", timeout=5)
            except OSError:
                time.sleep(0.3)
        raise TimeoutError("jupyter lab did not answer in time")

    def stop(self):
        try:
            self.request("/api/shutdown", method="POST", timeout=10)
            self.proc.wait(timeout=30)
        except Exception:
            os.killpg(self.proc.pid, 9)
            self.proc.wait()
        self.log.close()


async def run_cells(server: Server, kernel_id: str, cells: list[str], timeout: float = 120) -> list[dict]:
    """Execute ``cells`` one by one over the kernel's websocket; return the error messages (none expected)."""
    from tornado.websocket import websocket_connect

    url = f"ws://{server.base}/api/kernels/{kernel_id}/channels?token={TOKEN}"
    ws = await websocket_connect(url)
    session, errors = uuid.uuid4().hex, []
    for code in cells:
        msg_id = uuid.uuid4().hex
        await ws.write_message(json.dumps({
            "header": {"msg_id": msg_id, "username": "test", "session": session, "msg_type": "execute_request",
                       "version": "5.3"},
            "parent_header": {}, "metadata": {}, "channel": "shell", "buffers": [],
            "content": {"code": code, "silent": False, "store_history": True, "user_expressions": {},
                        "allow_stdin": False, "stop_on_error": True}}))
        replied = idle = False
        while not (replied and idle):
            raw = await asyncio.wait_for(ws.read_message(), timeout)
            if raw is None:
                raise RuntimeError("the kernel's websocket closed")
            if not isinstance(raw, str):
                continue  # a binary frame (widget buffers)
            msg = json.loads(raw)
            if msg.get("parent_header", {}).get("msg_id") != msg_id:
                continue
            kind = msg["msg_type"]
            if kind == "error":
                errors.append({"code": code[:200], "ename": msg["content"]["ename"], "evalue": msg["content"]["evalue"]})
            elif kind == "execute_reply":
                replied = True
            elif kind == "status" and msg["content"]["execution_state"] == "idle":
                idle = True
        if errors:
            break
    ws.close()
    return errors


@pytest.mark.slow
def test_jupyterlab_opens_runs_and_pairs_a_chapter(tmp_path):
    (tmp_path / "chapters").mkdir()
    shutil.copy(ROOT / CHAPTER, tmp_path / CHAPTER)
    shutil.copy(ROOT / "jupytext.toml", tmp_path / "jupytext.toml")
    server = Server(tmp_path)
    try:
        server.wait_ready()
        # jupytext's contents manager opens the MyST file as a notebook
        model = server.request(f"/api/contents/{CHAPTER}?type=notebook")
        assert model["type"] == "notebook"
        cells = [c["source"] for c in model["content"]["cells"] if c["cell_type"] == "code"]
        assert len(cells) > 10
        # JupyterLab ships the MyST renderer to the browser
        page = server.request("/lab")
        assert '"name": "jupyterlab-myst"' in page and '"name": "jupyterlab-jupytext"' in page
        # a kernel started by the server, in the chapter's folder, runs every cell
        session = server.request("/api/sessions", "POST", {"path": CHAPTER, "type": "notebook", "name": "",
                                                           "kernel": {"name": "python3"}})
        errors = asyncio.run(run_cells(server, session["kernel"]["id"], cells))
        assert errors == []
        # saving writes the paired notebook beside the Markdown, which stays the book's source,
        # byte for byte: JupyterLab writes the running kernel's spec into the metadata before a
        # save, and the chapters carry exactly that spec in their headers
        before = (tmp_path / CHAPTER).read_bytes()
        spec = server.request("/api/kernelspecs")["kernelspecs"]["python3"]["spec"]
        content = dict(model["content"])
        content["metadata"] = dict(content["metadata"], kernelspec={
            "display_name": spec["display_name"], "language": spec["language"], "name": "python3"})
        server.request(f"/api/contents/{CHAPTER}", "PUT", {"type": "notebook", "format": "json",
                                                           "content": content})
        paired = tmp_path / "chapters" / "01_rotations.ipynb"
        assert paired.exists()
        assert json.loads(paired.read_text())["cells"][0]["source"]
        assert (tmp_path / CHAPTER).read_bytes() == before
    finally:
        server.stop()
    assert server.proc.returncode is not None


def test_every_chapter_carries_the_kernelspec_jupyterlab_writes():
    """So that running and saving a chapter in JupyterLab leaves its header as it was."""
    import jupytext
    from jupyter_client.kernelspec import KernelSpecManager

    spec = KernelSpecManager().get_kernel_spec("python3")
    want = {"display_name": spec.display_name, "language": spec.language, "name": "python3"}
    for md in sorted((ROOT / "chapters").glob("*.md")):
        assert jupytext.read(md).metadata["kernelspec"] == want, md.name
