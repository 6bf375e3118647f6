"""``curripo simulate``: a scripted population driving a running service over HTTP, end to end.

Creates N scripted users (each with its ground truth in ``scripted``, so the service measures G of
every checkpoint and reports the policy-level agreement of each reward model with it), labels K
queries each with the oracle or B-Pref teacher (judging from ``GET /segments/{id}`` alone), trains
the bank, runs a traversal, polls the jobs, then downloads each user's served checkpoint as a robot
would (curripo_client) and measures its ground-truth satisfaction G_u -> W_util / W_nash / W_egal.
"""

from __future__ import annotations

import sys
import time

import httpx
import numpy as np
from pydantic import ValidationError

from app.models import TraversalParams
from curripo_client import Client as RobotClient
from curripo_core.config import TeacherConfig
from curripo_core.metrics import evaluate_policy, welfare
from curripo_core.queries import QUERY_STRATEGIES
from curripo_core.tasks import Task, get_task
from curripo_core.users import Population, label_pair, myopic_weights, sample_population, segment_returns

ONBOARD_TIMEOUT_S = 600.0
"""how long a joining user may wait for its onboarded policy before the run fails (loudly)."""
CHOICE = {1.0: "a", 0.0: "b", 0.5: "equal"}  # label_pair: 1.0 = xi^1 better; we pass (b, a) so xi^1 = a


def parse_targets(spec: str, n: int, task: Task) -> list[float]:
    """``--targets``: "LO:HI" (n targets evenly spaced, both ends included) or n comma-separated
    values, each finite and inside the task's user range (the range the ground truth is defined on)."""
    lo_r, hi_r = task.user_ranges[0]
    try:
        if ":" in spec:
            lo, hi = (float(x) for x in spec.split(":"))
            vals = [lo] if n == 1 else np.linspace(lo, hi, n).tolist()
        else:
            vals = [float(x) for x in spec.split(",")]
    except ValueError as e:
        raise ValueError(f"--targets wants LO:HI or {n} comma-separated numbers, got {spec!r}") from e
    if len(vals) != n:
        raise ValueError(f"--targets gives {len(vals)} targets for {n} users")
    bad = [v for v in vals if not (np.isfinite(v) and lo_r <= v <= hi_r)]
    if bad:
        raise ValueError(f"--targets {bad} outside {task.name}'s user range [{lo_r:g}, {hi_r:g}]")
    return [float(v) for v in vals]


def population(task: Task, users: int, seed: int, targets: list[float] | None) -> Population:
    """The scripted users: sampled as the experiments sample them (paper, User Sampling), or at the
    given targets with the task's tolerance and bandwidth, as every sampled user has."""
    if targets is None:
        return sample_population(task, users, seed)
    n = len(targets)
    return Population(
        targets=np.asarray(targets, dtype=np.float64)[:, None],
        eta=np.tile(np.asarray(task.eta, dtype=np.float64), (n, 1)),
        b=np.full(n, task.bandwidth),
        task=task.name,
    )


class Client:
    def __init__(self, url: str, admin: str, timeout: float = 60.0):
        self.http = httpx.Client(base_url=url.rstrip("/"), timeout=timeout)
        self.admin = admin

    def auth(self, token: str | None = None) -> dict:
        return {"Authorization": f"Bearer {token or self.admin}"}

    def call(self, method: str, path: str, token: str | None = None, **kw):
        r = self.http.request(method, path, headers=self.auth(token), **kw)
        if r.status_code >= 400:
            raise RuntimeError(f"{method} {path} -> {r.status_code}: {r.text[:300]}")
        return r

    def wait_job(self, job_id: int, what: str, log) -> dict:
        from tqdm import tqdm

        bar = tqdm(
            total=100, desc=what, file=sys.stderr, leave=True, bar_format="{desc}: {percentage:3.0f}%|{bar}| {postfix}"
        )
        try:
            while True:
                j = self.call("GET", f"/jobs/{job_id}").json()
                bar.n = round(100 * j["progress"])
                bar.set_postfix_str(j["message"][:60])
                if j["status"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(1.0)
        finally:
            bar.close()
        if j["status"] != "succeeded":
            raise RuntimeError(f"{what} job {job_id} {j['status']}: {j['error']}")
        return j


def simulate(
    url: str,
    admin: str,
    task: str = "hc-1d",
    users: int = 12,
    feedback: str = "oracle",
    labels: int = 200,
    seed: int = 0,
    budget: int | None = None,
    params: dict | None = None,
    episodes: int = 10,
    targets: list[float] | None = None,
    join_targets: list[float] | None = None,
    grow: bool = False,
    query_strategy: str | None = None,
    round_labels: int = 0,
    stage_labels: int = 0,
    log=lambda m: print(m, file=sys.stderr, flush=True),
) -> dict:
    """With ``join_targets``: after the traversal, one user per target joins (while a second traversal over the
    first users runs), labels as many pairs and trains alone; each one's seconds from its last label to an
    ``/act`` answer from its onboarded checkpoint, that checkpoint's G, and the G a fresh traversal over
    everyone then serves it (``joined`` in the result). With ``grow`` besides: before that fresh traversal, the
    first traversal's wake is continued over everyone (``POST /traversals {"continue": id}``), and every user's G
    from the grown wake and from the fresh one, with each one's env steps, are in ``joined.grown`` / ``.fresh``.
    With ``stage_labels``: while the first traversal runs, each time it has finished stages it had not before,
    every user answers that many more queries (the strategy's: an active list is prepared again after each stage,
    over the pool and the wake's probe segments) and one training refits them all, which the traversal reads
    from its next round's end (the service's following); ``stage_rounds`` in the result says what was asked.
    Labelling and training take time the traversal does not wait for, so a fast stage may go by unasked."""
    if grow and not join_targets:
        raise ValueError("grow continues the wake for users who join: give join_targets")
    if query_strategy is not None and query_strategy not in QUERY_STRATEGIES:
        raise ValueError(f"query_strategy must be one of {', '.join(QUERY_STRATEGIES)}, got {query_strategy!r}")
    if round_labels < 0 or stage_labels < 0:
        raise ValueError("round_labels and stage_labels must be >= 0")
    ask = {} if query_strategy is None else {"params": {"strategy": query_strategy}}
    t0 = time.perf_counter()
    t = get_task(task)
    if t.n_features > 1:
        raise ValueError("simulate samples 1-D populations; 2-D users need the pool's feasible region")
    pop = population(t, users, seed, targets)
    if join_targets:
        extra = population(t, len(join_targets), seed, join_targets)
        pop = Population(
            targets=np.concatenate([pop.targets, extra.targets]),
            eta=np.concatenate([pop.eta, extra.eta]),
            b=np.concatenate([pop.b, extra.b]),
            task=pop.task,
        )
    p = dict(params or {})
    if budget:
        p["budget_steps"] = int(budget)
    try:  # the service's own rules, before a user is created: a refused field costs nothing
        TraversalParams.model_validate(p)
    except ValidationError as e:
        raise ValueError(f"traversal params refused: {e.errors()[0]['msg']} ({e.errors()[0]['loc']})") from e
    c = Client(url, admin)
    health = c.http.get("/health").json()
    while not health["pool"]["ready"]:
        log(f"waiting for the pool: {100 * health['pool']['progress']:.0f}% {health['pool']['message']}")
        time.sleep(5)
        health = c.http.get("/health").json()
    rng = np.random.default_rng(seed + 99)
    cfg = TeacherConfig()
    seg_cache: dict[int, np.ndarray] = {}
    probe_segments: set[int] = set()

    def feats(sid: int, token: str) -> np.ndarray:
        if sid not in seg_cache:
            got = c.call("GET", f"/segments/{sid}", token).json()
            seg_cache[sid] = np.asarray(got["features"], dtype=np.float64)
            if got.get("checkpoint_id") is not None:
                probe_segments.add(sid)
        return seg_cache[sid]

    def create(u: int, name: str) -> tuple[int, str]:
        profile = {"target": pop.targets[u].tolist(), "eta": pop.eta[u].tolist(), "bandwidth": float(pop.b[u])}
        r = c.call("POST", "/users", json={"name": f"{name} (target {pop.targets[u, 0]:.2f})", "scripted": profile})
        return r.json()["id"], r.json()["token"]

    def join(u: int, name: str) -> tuple[int, str, float]:
        """Scripted user ``u`` of ``pop`` created and labelling ``labels`` pairs: (id, token, monotonic time of
        its last label's answer)."""
        uid, tok = create(u, name)
        answer(u, uid, tok, labels)
        return uid, tok, time.monotonic()

    def answer(u: int, uid: int, tok: str, n: int) -> int:
        """User ``u`` (service id ``uid``) asks for n pairs (by ``query_strategy``) and answers them by its rule;
        returns how many of them showed a probe segment (a gait of the wake)."""
        queries = [c.call("GET", f"/users/{uid}/queries/next", tok, **ask).json() for _ in range(n)]
        rbar = None
        if feedback == "noisy":  # the teacher's mean myopic return over the segments it was shown
            segs = np.stack([feats(s, tok) for q in queries for s in q["segments"]])
            w = myopic_weights(segs.shape[1], cfg.myopic_gamma)
            rbar = float(segment_returns(pop.select(u), segs, w).mean())
        items = []
        for q in queries:
            a, b = q["segments"]
            y = label_pair(pop, u, feats(b, tok), feats(a, tok), feedback, rbar, rng, cfg)
            items.append({"query_id": q["query_id"], "choice": CHOICE.get(y, "skip")})
        for i in range(0, len(items), 200):
            c.call("POST", f"/users/{uid}/preferences", tok, json={"items": items[i : i + 200]})
        log(f"user {uid}: target {pop.targets[u, 0]:.2f}, {n} labels")  # the service's id, as the table
        return sum(any(sid in probe_segments for sid in q["segments"]) for q in queries)

    def follow(job_id: int, tid: int) -> list[dict]:
        """``stage_labels`` more labels of every user and a training, after each stage of running traversal
        ``tid`` (polled) that was not asked about yet; until the traversal's job ends."""
        rounds: list[dict] = []
        seen = 0
        while c.call("GET", f"/jobs/{job_id}").json()["status"] in ("queued", "running"):
            n = c.call("GET", f"/traversals/{tid}").json()["stage_count"]
            if n <= seen:
                time.sleep(2.0)
                continue
            seen = n
            shown = sum(answer(u, uid, tok, stage_labels) for u, (uid, tok) in enumerate(zip(ids, tokens)))
            train = c.call("POST", "/reward-models/train", json={"user_ids": ids}).json()["job_id"]
            c.wait_job(train, f"reward models after stage {n}", log)
            running = c.call("GET", f"/jobs/{job_id}").json()["status"] == "running"
            acc = [c.call("GET", f"/users/{uid}").json()["reward_model"]["accuracy"] for uid in ids]
            rounds.append(
                {
                    "after_stages": n,
                    "labels": stage_labels,
                    "pairs_showing_a_probe": shown,
                    "accuracy": acc,
                    "trained_while_running": running,  # False: the traversal ended first and never read them
                }
            )
        return rounds

    def served(cols: list[int], ids: list[int], tokens: list[str], agree: dict) -> list[dict]:
        """Each user's served checkpoint, downloaded and driven as the user's robot runs it (curripo_client): its
        G by the user's own ground truth, over the stochastic policy as the experiments evaluate it. The numpy
        backend runs the checkpoint's weights (ServedPolicy, the experiments' actions to 1e-6); ONNX's are
        the same to 1e-5 (tests/app/test_client.py)."""
        out = []
        for u, uid, tok in zip(cols, ids, tokens):
            policy = RobotClient(url, tok, uid).policy("numpy", refresh_s=0)
            pol = policy.served
            g, _, info = evaluate_policy(t, policy, pop.select(u), episodes=episodes, seed=seed * 31 + u)
            out.append(
                {
                    "user_id": uid,
                    "target": float(pop.targets[u, 0]),
                    "checkpoint_id": pol["checkpoint_id"],
                    "how": pol["how"],
                    "competence": pol["competence"],
                    "G": float(g[0]),
                    "velocity": info["mean_velocity"],
                    "rho": agree.get("per_user", {}).get(str(uid)),
                    "serve_regret": agree.get("serve_regret", {}).get(str(uid)),
                }
            )
        return out

    def onboarding(ids: list[int]) -> dict:
        assert join_targets is not None
        load = c.call("POST", "/traversals", json={"params": p, "user_ids": ids}).json()  # runs meanwhile
        new_ids, new_tokens, rows = [], [], []
        for j in range(len(join_targets)):
            uid, tok, t_last = join(users + j, f"joined-{seed}-{j}")
            train = c.call("POST", "/reward-models/train", json={"user_ids": [uid]}).json()["job_id"]
            while (r := c.http.get(f"/users/{uid}/policy", headers=c.auth(tok))).status_code == 404:
                j = c.call("GET", f"/jobs/{train}").json()
                if j["status"] in ("failed", "cancelled"):
                    raise RuntimeError(f"user {uid}'s training job {train} {j['status']}: {j['error']}")
                if j["status"] == "succeeded" and not j["result"].get("onboarded"):
                    raise RuntimeError(
                        f"user {uid} was trained but not onboarded (no finished traversal with stored probes?)"
                    )
                if time.monotonic() - t_last > ONBOARD_TIMEOUT_S:
                    raise RuntimeError(f"user {uid} was not served within {ONBOARD_TIMEOUT_S:.0f} s of its last label")
                time.sleep(0.2)
            if r.status_code != 200:
                raise RuntimeError(f"GET /users/{uid}/policy -> {r.status_code}: {r.text[:300]}")
            c.call("POST", f"/users/{uid}/act", tok, json={"observation": [0.0] * r.json()["obs_dim"]})
            seconds = time.monotonic() - t_last
            running = c.call("GET", f"/jobs/{load['job_id']}").json()["status"] == "running"
            log(f"user {uid} joined: served ({r.json()['how']}) {seconds:.1f} s after its last label")
            rows.append({"seconds_to_act": round(seconds, 2), "traversal_running": running})
            new_ids.append(uid)
            new_tokens.append(tok)
        # it was there to be running while users joined; its wake is not measured (409: it finished already)
        if (r := c.http.post(f"/jobs/{load['job_id']}/cancel", headers=c.auth())).status_code not in (200, 409):
            raise RuntimeError(f"POST /jobs/{load['job_id']}/cancel -> {r.status_code}: {r.text[:300]}")
        cols = [users + j for j in range(len(join_targets))]
        onboarded = served(cols, new_ids, new_tokens, {})
        everyone = (list(range(users)) + cols, ids + new_ids, tokens + new_tokens)
        compared = {}
        if grow:  # the first wake continued over everyone, with its own settings
            g = c.call("POST", "/traversals", json={"continue": first, "user_ids": ids + new_ids}).json()
            c.wait_job(g["job_id"], f"traversal {first}'s wake grown for everyone", log)
            compared["grown"] = wake_served(g["traversal_id"], *everyone)
        fresh = c.call("POST", "/traversals", json={"params": p, "user_ids": ids + new_ids}).json()
        c.wait_job(fresh["job_id"], "a fresh traversal over everyone", log)
        if grow:
            compared["fresh"] = wake_served(fresh["traversal_id"], *everyone)
        again = served(cols, new_ids, new_tokens, {})
        for row, o, f in zip(rows, onboarded, again):
            row.update(
                user_id=o["user_id"],
                target=o["target"],
                onboarded={k: o[k] for k in ("checkpoint_id", "how", "competence", "G", "velocity")},
                fresh={k: f[k] for k in ("checkpoint_id", "how", "competence", "G", "velocity")},
            )
        return {
            "load_traversal_id": load["traversal_id"],
            "fresh_traversal_id": fresh["traversal_id"],
            "users": rows,
            **compared,
        }

    def wake_served(tid: int, cols: list[int], uids: list[int], toks: list[str]) -> dict:
        """A traversal's cost and what it serves: its stages and env steps (a grown one's own), and the G of
        every user it serves, the joined users' and the first users' welfare apart."""
        tr = c.call("GET", f"/traversals/{tid}").json()
        rows = served(cols, uids, toks, tr.get("agreement") or {})
        joined_ids = set(uids[users:])
        return {
            "traversal_id": tid,
            "continued_from": tr.get("continued_from"),
            "inherited": tr.get("inherited", 0),
            "stages": tr["stage_count"],
            "env_steps": tr["env_steps"],
            "stop_reason": tr["stop_reason"],
            "joined_W": welfare(np.array([x["G"] for x in rows if x["user_id"] in joined_ids])),
            "first_W": welfare(np.array([x["G"] for x in rows if x["user_id"] not in joined_ids])),
            "per_user": rows,
        }

    ids, tokens = [], []
    for u in range(users):
        uid, tok = create(u, f"scripted-{seed}-{u}")
        ids.append(uid)
        tokens.append(tok)
    # labels in rounds, a training after each (an active strategy asks from the newest model's prepared list)
    trace: list[list[tuple[int, float | None]]] = [[] for _ in ids]
    given = 0
    while given < labels:
        n = labels - given if not round_labels else min(round_labels, labels - given)
        for u, (uid, tok) in enumerate(zip(ids, tokens)):
            answer(u, uid, tok, n)
        given += n
        job = c.call("POST", "/reward-models/train", json={"user_ids": ids}).json()["job_id"]
        c.wait_job(job, f"reward models after {given} labels each", log)
        for u, uid in enumerate(ids):
            rm = c.call("GET", f"/users/{uid}").json()["reward_model"]
            trace[u].append((given, rm["accuracy"]))
    r = c.call("POST", "/traversals", json={"params": p, "user_ids": ids}).json()  # its own users alone
    stage_rounds = follow(r["job_id"], r["traversal_id"]) if stage_labels else []
    c.wait_job(r["job_id"], "traversal", log)
    first = r["traversal_id"]
    trav = c.call("GET", f"/traversals/{r['traversal_id']}").json()
    agree = trav.get("agreement") or {}  # the service's policy-level agreement (its own G per checkpoint)
    per_user = served(list(range(users)), ids, tokens, agree)
    for row, tr in zip(per_user, trace):
        row["accuracy_trace"] = tr
        row["labels_to_90"] = next((n for n, a in tr if a is not None and a >= 0.9), None)
    joined = None if not join_targets else onboarding(ids)
    G = np.array([x["G"] for x in per_user])
    return {
        "task": task,
        "users": users,
        "feedback": feedback,
        "labels": labels,
        "query_strategy": query_strategy,
        "round_labels": round_labels,
        "stage_labels": stage_labels,
        "stage_rounds": stage_rounds,
        "labels_per_user": labels + stage_labels * len(stage_rounds),
        **welfare(G),
        "traversal_id": r["traversal_id"],
        "stop_reason": trav["stop_reason"],
        "stop_detail": trav.get("stop_detail"),
        "stages": trav["stage_count"],
        "env_steps": trav["env_steps"],
        "per_user": per_user,
        "agreement": trav.get("agreement"),
        **({} if joined is None else {"joined": joined}),
        "wall_time_s": round(time.perf_counter() - t0, 1),
    }
