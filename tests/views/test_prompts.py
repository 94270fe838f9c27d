"""Appearance prompts: templates, hints, seeds, and the OpenAI-compatible backend against a fake
local server (no network)."""

from __future__ import annotations

import json
import logging
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from stages.views.prompts import (
    FIRST_USER_PROMPT,
    MORE_USER_PROMPT,
    SYSTEM_PROMPT,
    appearance_seed,
    llm_prompts,
    prompt_hints,
    template_prompts,
)

SECRET = "sk-test-3f9a-very-secret-key"


def test_template_prompts_are_distinct_seeded_and_name_the_subject():
    prompts = template_prompts("sea urchin shell", 400, np.random.default_rng(0))
    assert len(prompts) == 400 and len(set(prompts)) == 400
    assert all("sea urchin shell" in p for p in prompts)
    assert template_prompts("sea urchin shell", 400, np.random.default_rng(0)) == prompts
    assert template_prompts("sea urchin shell", 400, np.random.default_rng(1)) != prompts
    words = [len(p.split()) for p in prompts]
    assert min(words) >= 10 and max(words) <= 35
    with pytest.raises(ValueError, match="subject must be a short description"):
        template_prompts("  ", 3, np.random.default_rng(0))


def test_prompt_hints_read_colours_material_and_pattern():
    hints = prompt_hints(
        "A sea urchin shell in smoky purple and coral pink patinated bronze, striped, worn."
    )
    assert len(hints.colours) == 2  # "bronze" belongs to the material, not the palette
    assert hints.colours.dtype == np.float32 and hints.colours.max() <= 1.0
    assert hints.colours[0][2] > hints.colours[0][1]  # purple: more blue than green
    assert hints.material == "metal" and hints.pattern == "stripes"
    plain = prompt_hints("spot the cow")
    assert plain.colours.shape == (0, 3) and plain.material is None and plain.pattern is None


def test_appearance_seed_is_stable_and_distinct():
    a = appearance_seed("A red cow.", 0)
    assert a == appearance_seed("A red cow.", 0)
    assert 0 <= a < 2**63
    assert len({a, appearance_seed("A red cow!", 0), appearance_seed("A red cow.", 1)}) == 3


class _FakeChat(BaseHTTPRequestHandler):
    """POST /v1/chat/completions: records the request, answers with `server.reply(messages)`
    or with `server.status` and an error body that echoes the key, as some servers do."""

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.requests.append(
            {"path": self.path, "auth": self.headers.get("Authorization"), "body": body}
        )
        if self.server.status != 200:
            payload = {"error": {"message": f"Incorrect API key provided: {SECRET}"}}
        else:
            payload = {
                "id": "chatcmpl-1",
                "object": "chat.completion",
                "created": 0,
                "model": body["model"],
                "choices": [
                    {
                        "index": 0,
                        "message": {"role": "assistant", "content": self.server.reply(body)},
                        "finish_reason": "stop",
                    }
                ],
            }
        data = json.dumps(payload).encode()
        self.send_response(self.server.status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def log_message(self, *args):
        pass


@pytest.fixture
def fake_server():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _FakeChat)
    server.requests, server.status = [], 200
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def _numbered_reply(body):
    """Answers with as many numbered prompts as the last user message asks for."""
    words = body["messages"][-1]["content"].split()
    count = int(words[words.index("Generate") + 1] if "Generate" in words else words[3])
    start = sum(m["role"] == "assistant" for m in body["messages"]) * 1000
    return "Here you go:\n" + "\n".join(
        f'{i + 1}. "A sea urchin shell in tone {start + i}, rows of tiny spines."'
        for i in range(count)
    )


def test_llm_prompts_holds_the_papers_conversation(fake_server):
    pytest.importorskip("openai")
    fake_server.reply = _numbered_reply
    url = f"http://127.0.0.1:{fake_server.server_port}/v1"
    prompts = llm_prompts("sea urchin shell", 25, base_url=url, model="tiny", api_key=SECRET)
    assert len(prompts) == 25 and len(set(prompts)) == 25
    assert prompts[0] == "A sea urchin shell in tone 0, rows of tiny spines."
    assert prompts[10] == "A sea urchin shell in tone 1000, rows of tiny spines."
    first, second = fake_server.requests
    assert first["path"] == "/v1/chat/completions" and first["auth"] == f"Bearer {SECRET}"
    assert first["body"]["model"] == "tiny"
    assert first["body"]["messages"] == [
        {"role": "system", "content": SYSTEM_PROMPT},
        {"role": "user", "content": FIRST_USER_PROMPT.format(count=10, subject="sea urchin shell")},
    ]
    assert "**sea urchin shell**" in first["body"]["messages"][1]["content"]
    follow_up = second["body"]["messages"]
    assert follow_up[2]["role"] == "assistant" and follow_up[2]["content"].startswith("Here")
    assert follow_up[3]["content"] == MORE_USER_PROMPT.format(count=15, subject="sea urchin shell")


def test_llm_prompts_reports_too_few_distinct_prompts(fake_server):
    pytest.importorskip("openai")
    fake_server.reply = lambda body: "A grey shell.\nA grey shell.\n- a GREY shell."
    url = f"http://127.0.0.1:{fake_server.server_port}/v1"
    with pytest.raises(RuntimeError, match="gave 1 distinct prompts of the 5 asked after 2"):
        llm_prompts("shell", 5, base_url=url, model="tiny", api_key=SECRET, max_requests=2)


def test_secret_never_reaches_errors_or_logs(fake_server, caplog, capsys):
    pytest.importorskip("openai")
    fake_server.status = 401
    url = f"http://127.0.0.1:{fake_server.server_port}/v1"
    for logger in (None, "openai"):
        caplog.set_level(logging.DEBUG, logger=logger)
    with pytest.raises(RuntimeError) as info:
        llm_prompts("shell", 5, base_url=url, model="tiny", api_key=SECRET)
    message = str(info.value)
    assert "AuthenticationError" in message and "***" in message and url in message
    assert SECRET not in message
    assert info.value.__cause__ is None and info.value.__suppress_context__
    assert fake_server.requests[0]["auth"] == f"Bearer {SECRET}"  # it was sent, to the server
    captured = capsys.readouterr()
    assert "POST" in caplog.text  # the client did log at debug level
    assert SECRET not in caplog.text + captured.out + captured.err


def test_missing_openai_gives_an_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "openai", None)
    with pytest.raises(ImportError, match=r"pip install 'gloss-pipeline\[llm\]'"):
        llm_prompts("shell", 5, base_url="http://127.0.0.1:9/v1", model="m", api_key=SECRET)
