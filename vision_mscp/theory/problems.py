"""Small goal-conditioned MDPs on which Section 3's theory can be watched at work.

Every problem is a finite, discounted, goal-conditioned MDP with ``S = G`` (Section 2). As a linear
MDP (Definition 2.1) it has one-hot features: ``psi(s, a) = e_(s,a)`` and ``varphi(s) = e_s``.

Each problem also carries the *outcome set* the learner is told (Definition 3.1): for every state
``s`` a list of next-state distributions ``P_z(. | s)``, one per abstract action ``z``, without the
map from real actions to ``z``. A problem is identifiable when that list is exactly the set of
``P(. | s, a)`` over real actions; :func:`is_identifiable` checks it.

Problems:

* :func:`grid_maze` - deterministic moves in a walled grid (identifiable: Appendix D's first example);
* :func:`slippery_maze` - each move slips sideways with a known probability (stochastic, still
  identifiable, since the learner is told the slip model);
* :func:`lqg_problem` - a discretised linear-quadratic-Gaussian system ``x' = a x + b u + v``,
  ``v ~ N(0, sigma^2)`` (Appendix D's second example);
* :func:`river_maze` - the failure case: in the river, actions do nothing and the current moves
  the agent at random, with exactly the next-state law a random behaviour policy produces on land.
  Passive data cannot tell the river from land, so the learner's assumed (deterministic) outcome
  sets are wrong there and the dynamics are not identifiable from the data.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import erf, sqrt

import numpy as np

# Real actions of the grid problems: stay, up, down, left, right.
GRID_MOVES: tuple[tuple[int, int], ...] = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))

MAZE_LAYOUT: tuple[str, ...] = (
    "#########",
    "#S..#...#",
    "#.#.#.#.#",
    "#.#...#.#",
    "#.#####.#",
    "#.....#G#",
    "#########",
)

# Two ways from S to G: six steps straight across the river '~', or ten round the wall.
RIVER_LAYOUT: tuple[str, ...] = (
    "#########",
    "#S.~~~.G#",
    "#.#####.#",
    "#.......#",
    "#########",
)


@dataclass(frozen=True)
class GoalMDP:
    """A finite goal-conditioned MDP with the outcome sets its learner is told.

    Attributes:
        name: short identifier used in outputs.
        transitions: ``P[s, a, s']``, shape ``(S, A, S)``; rows sum to one.
        rewards: ``r[s, g]``, shape ``(S, S)``, in ``[0, r_max]`` (Section 2: reward of state s for goal g).
        gamma: discount factor.
        outcome_sets: ``P_z[s, z, s']``, shape ``(S, Z, S)``: the known outcome set Phi(s) of
            Definition 3.1 in an order unrelated to the real actions (short lists are padded by
            repeating an entry, which leaves ``max_z`` unchanged).
        start_state: where every online episode starts.
        target_goal: the goal of the online phase (the regret of Eq. 3 is for one goal).
        horizon: online episode length; the state is reset to ``start_state`` after it.
        description: one line for people.
    """

    name: str
    transitions: np.ndarray
    rewards: np.ndarray
    gamma: float
    outcome_sets: np.ndarray
    start_state: int
    target_goal: int
    horizon: int
    description: str

    @property
    def n_states(self) -> int:
        return int(self.transitions.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.transitions.shape[1])

    @property
    def r_max(self) -> float:
        return float(self.rewards.max())

    @property
    def v_max(self) -> float:
        """``V_max = r_max / (1 - gamma)`` (Lemma F.3)."""
        return self.r_max / (1.0 - self.gamma)


def outcome_set_from_transitions(
    transitions: np.ndarray, rng: np.random.Generator | None = None
) -> np.ndarray:
    """The set ``{P(. | s, a) : a}`` for every ``s``, deduplicated, shuffled, padded: ``(S, Z, S)``.

    The shuffle makes plain that the learner is given outcomes, not which action causes which.
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    n_states = transitions.shape[0]
    per_state = []
    for s in range(n_states):
        _, first = np.unique(np.round(transitions[s], 12), axis=0, return_index=True)
        rows = transitions[s][np.sort(first)]
        per_state.append(rows[rng.permutation(len(rows))])
    width = max(len(rows) for rows in per_state)
    out = np.empty((n_states, width, n_states))
    for s, rows in enumerate(per_state):
        out[s, : len(rows)] = rows
        out[s, len(rows) :] = rows[0]
    return out


def is_identifiable(transitions: np.ndarray, outcome_sets: np.ndarray, atol: float = 1e-9) -> bool:
    """Definition 3.1: every ``P(. | s, a)`` is some ``P_z(. | s)`` and every ``P_z`` is some action's."""
    # distance[s, a, z] = max_s' |P(s'|s,a) - P_z(s'|s)|
    distance = np.abs(transitions[:, :, None, :] - outcome_sets[:, None, :, :]).max(axis=-1)
    every_action_has_outcome = (distance.min(axis=2) <= atol).all()
    every_outcome_has_action = (distance.min(axis=1) <= atol).all()
    return bool(every_action_has_outcome and every_outcome_has_action)


def _parse_grid(layout: tuple[str, ...]) -> tuple[dict[tuple[int, int], int], dict[str, list[int]]]:
    cells: dict[tuple[int, int], int] = {}
    marks: dict[str, list[int]] = {"S": [], "G": [], "~": []}
    for i, row in enumerate(layout):
        for j, ch in enumerate(row):
            if ch == "#":
                continue
            if ch not in ".SG~":
                raise ValueError(f"grid layout: unknown cell {ch!r} at row {i}, column {j}")
            cells[(i, j)] = len(cells)
            if ch in marks:
                marks[ch].append(cells[(i, j)])
    if len(marks["S"]) != 1 or len(marks["G"]) != 1:
        raise ValueError("grid layout: needs exactly one 'S' and one 'G'")
    return cells, marks


def _grid_land_transitions(cells: dict[tuple[int, int], int], slip: float) -> np.ndarray:
    """``P[s, a, s']`` for walking: a move goes where it points (or stays at a wall); with
    probability ``slip`` it goes to one of the two perpendicular directions instead."""
    n = len(cells)
    index_to_cell = {v: k for k, v in cells.items()}

    def target(s: int, move: tuple[int, int]) -> int:
        i, j = index_to_cell[s]
        return cells.get((i + move[0], j + move[1]), s)

    transitions = np.zeros((n, len(GRID_MOVES), n))
    for s in range(n):
        for a, move in enumerate(GRID_MOVES):
            if move == (0, 0) or slip == 0.0:
                transitions[s, a, target(s, move)] += 1.0
                continue
            transitions[s, a, target(s, move)] += 1.0 - slip
            for side in ((move[1], move[0]), (-move[1], -move[0])):  # the two perpendicular moves
                transitions[s, a, target(s, side)] += slip / 2.0
    return transitions


def _goal_indicator_rewards(n_states: int) -> np.ndarray:
    return np.eye(n_states)  # r(s, g) = 1[s = g]


def grid_maze(
    layout: tuple[str, ...] = MAZE_LAYOUT,
    gamma: float = 0.9,
    slip: float = 0.0,
    horizon: int = 40,
    name: str = "maze",
    seed: int = 0,
) -> GoalMDP:
    """A walled grid with actions stay/up/down/left/right; reward ``1[s = g]``.

    With ``slip = 0`` the moves are deterministic, hence identifiable (Appendix D); with
    ``slip > 0`` see :func:`slippery_maze`.
    """
    cells, marks = _parse_grid(layout)
    transitions = _grid_land_transitions(cells, slip)
    kind = "deterministic" if slip == 0.0 else f"slip {slip:g}"
    return GoalMDP(
        name=name,
        transitions=transitions,
        rewards=_goal_indicator_rewards(len(cells)),
        gamma=gamma,
        outcome_sets=outcome_set_from_transitions(transitions, np.random.default_rng(seed)),
        start_state=marks["S"][0],
        target_goal=marks["G"][0],
        horizon=horizon,
        description=f"{len(cells)}-cell grid maze, {kind} moves, known outcome sets",
    )


def slippery_maze(slip: float = 0.2, gamma: float = 0.9, horizon: int = 40, seed: int = 0) -> GoalMDP:
    """The maze of :func:`grid_maze` where each move slips to a perpendicular cell with
    probability ``slip``. The learner is told the outcome distributions (not which action gives
    which), so the dynamics stay identifiable (Definition 3.1)."""
    return grid_maze(MAZE_LAYOUT, gamma=gamma, slip=slip, horizon=horizon, name="slippery_maze", seed=seed)


def river_maze(
    gamma: float = 0.9, horizon: int = 40, seed: int = 0, layout: tuple[str, ...] = RIVER_LAYOUT
) -> GoalMDP:
    """The failure case: a river whose current ignores the action (non-identifiable from data).

    On land, moves are deterministic. In a river cell every action leads to each of the five
    land outcomes (stay/up/down/left/right) with probability 1/5 - the very next-state law that a
    uniformly random behaviour policy produces on land. Passive data from such a policy therefore
    looks the same whether the river is land or current: action effects and noise cannot be told
    apart. The learner assumes the deterministic (land) outcome sets everywhere, which is wrong in
    the river, so ``outcome_sets`` here do *not* match ``transitions``.
    """
    cells, marks = _parse_grid(layout)
    land = _grid_land_transitions(cells, slip=0.0)
    transitions = land.copy()
    for s in marks["~"]:
        transitions[s, :, :] = land[s].mean(axis=0)  # the current: uniform over the land outcomes
    return GoalMDP(
        name="river_maze",
        transitions=transitions,
        rewards=_goal_indicator_rewards(len(cells)),
        gamma=gamma,
        outcome_sets=outcome_set_from_transitions(land, np.random.default_rng(seed)),  # assumed, wrong
        start_state=marks["S"][0],
        target_goal=marks["G"][0],
        horizon=horizon,
        description=(
            f"{len(cells)}-cell maze with a {len(marks['~'])}-cell river whose current ignores "
            "actions; the learner assumes deterministic moves (not identifiable from passive data)"
        ),
    )


def _normal_cdf(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.vectorize(erf)(x / sqrt(2.0)))


def lqg_problem(
    n_points: int = 25,
    half_width: float = 6.0,
    a: float = 0.9,
    b: float = 1.0,
    controls: tuple[float, ...] = (-2.0, -1.0, 0.0, 1.0, 2.0),
    noise_std: float = 1.0,
    reward_width: float = 2.0,
    start: float = -3.0,
    goal: float = 3.0,
    gamma: float = 0.9,
    horizon: int = 30,
    seed: int = 0,
) -> GoalMDP:
    """A discretised scalar linear-quadratic-Gaussian system (Appendix D).

    ``x' = a x + b u + v`` with ``v ~ N(0, noise_std^2)``, ``x`` on ``n_points`` grid points of
    ``[-half_width, half_width]`` (the Gaussian is integrated over each grid cell; the end cells
    take the tails). The reward is the quadratic ``1 - ((x - g) / reward_width)^2`` clipped at 0,
    so it lies in ``[0, 1]`` and depends on the state only, as Section 2 requires.

    The learner is told Appendix D's outcome set ``{N(x0, sigma^2) : x0 = a x + b u}`` - the
    distributions, not which control produces which - so the problem is identifiable.
    """
    grid = np.linspace(-half_width, half_width, n_points)
    step = grid[1] - grid[0]
    edges = np.concatenate(([-np.inf], (grid[:-1] + grid[1:]) / 2.0, [np.inf]))
    centres = a * grid[:, None] + b * np.asarray(controls)[None, :]  # (S, A): a x + b u
    cdf = _normal_cdf((edges[None, None, :] - centres[:, :, None]) / noise_std)
    transitions = np.diff(cdf, axis=-1)
    transitions /= transitions.sum(axis=-1, keepdims=True)
    rewards = np.clip(1.0 - ((grid[:, None] - grid[None, :]) / reward_width) ** 2, 0.0, None)
    start_state = int(np.argmin(np.abs(grid - start)))
    goal_state = int(np.argmin(np.abs(grid - goal)))
    return GoalMDP(
        name="lqg",
        transitions=transitions,
        rewards=rewards,
        gamma=gamma,
        outcome_sets=outcome_set_from_transitions(transitions, np.random.default_rng(seed)),
        start_state=start_state,
        target_goal=goal_state,
        horizon=horizon,
        description=(
            f"LQG x'={a:g}x+{b:g}u+N(0,{noise_std:g}^2) on {n_points} points (step {step:g}), "
            f"{len(controls)} controls, clipped quadratic reward"
        ),
    )


def build_problem(name: str, gamma: float = 0.9) -> GoalMDP:
    """The problem called ``name``: ``maze``, ``slippery_maze``, ``lqg`` or ``river_maze``."""
    builders = {
        "maze": lambda: grid_maze(gamma=gamma),
        "slippery_maze": lambda: slippery_maze(gamma=gamma),
        "lqg": lambda: lqg_problem(gamma=gamma),
        "river_maze": lambda: river_maze(gamma=gamma),
    }
    if name not in builders:
        raise KeyError(f"unknown problem {name!r}; choose from {sorted(builders)}")
    return builders[name]()


# ---------------------------------------------------------------------------------------------
# Exact planning on the true model (what the experimenter knows, to measure V* and regret)
# ---------------------------------------------------------------------------------------------


def policy_transition_matrix(transitions: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """``P_pi[..., s, s'] = P[s, pi(s), s']`` for deterministic policies ``policy[..., s]``."""
    states = np.arange(transitions.shape[0])
    return transitions[states, policy]


def evaluate_policies(
    transitions: np.ndarray, policy: np.ndarray, reward: np.ndarray, gamma: float
) -> np.ndarray:
    """Exact ``V^pi(s) = E_pi[sum_t gamma^t r(s_t)]`` for a batch of deterministic policies.

    Args:
        transitions: ``(S, A, S)``.
        policy: ``(B, S)`` integer actions.
        reward: ``(S,)`` or ``(B, S)`` rewards ``r(s, g)`` for the goal in question.
    Returns:
        ``(B, S)`` values, the solution of ``(I - gamma P_pi) V = r``.
    """
    p_pi = policy_transition_matrix(transitions, policy)  # (B, S, S)
    n = transitions.shape[0]
    system = np.eye(n)[None] - gamma * p_pi
    rhs = np.broadcast_to(reward, policy.shape)[..., None]
    return np.linalg.solve(system, rhs)[..., 0]


@dataclass(frozen=True)
class OptimalSolution:
    """``V*(s, g)`` and ``Q*(s, a, g)`` of the true MDP for every goal."""

    values: np.ndarray  # (S, G)
    q_values: np.ndarray  # (S, A, G)


def solve_optimal(mdp: GoalMDP, tol: float = 1e-12, max_rounds: int = 200) -> OptimalSolution:
    """Exact optimal values for every goal by policy iteration on the true model.

    Bellman optimality with state rewards (Section 2): ``Q*(s, a, g) = r(s, g) + gamma E[V*(s', g)]``.
    """
    p, r, gamma = mdp.transitions, mdp.rewards, mdp.gamma
    values = np.zeros((mdp.n_states, mdp.n_states))
    for _ in range(30):  # a few value-iteration sweeps give policy iteration a good start
        values = (r[:, None, :] + gamma * np.einsum("sat,tg->sag", p, values)).max(axis=1)
    policy = None
    for _ in range(max_rounds):
        q = r[:, None, :] + gamma * np.einsum("sat,tg->sag", p, values)  # (S, A, G)
        best = q.max(axis=1, keepdims=True)
        # keep the current action where it is still optimal, so that policy iteration terminates
        if policy is not None:
            current = np.take_along_axis(q, policy[:, None, :], axis=1)
            keep = current >= best - tol
            new_policy = np.where(keep[:, 0, :], policy, q.argmax(axis=1))
        else:
            new_policy = q.argmax(axis=1)
        if policy is not None and np.array_equal(new_policy, policy):
            break
        policy = new_policy  # (S, G)
        values = evaluate_policies(p, policy.T, r.T, gamma).T  # one goal per batch row
    q = r[:, None, :] + gamma * np.einsum("sat,tg->sag", p, values)
    return OptimalSolution(values=values, q_values=q)


def optimal_policy_distribution(solution: OptimalSolution, goal: int, tol: float = 1e-9) -> np.ndarray:
    """``pi*_g(a | s)``: uniform over the optimal actions at each state, shape ``(S, A)``."""
    q = solution.q_values[:, :, goal]
    optimal = q >= q.max(axis=1, keepdims=True) - tol * max(1.0, float(np.abs(q).max()))
    return optimal / optimal.sum(axis=1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# Passive (action-free) data
# ---------------------------------------------------------------------------------------------


def sample_next_states(
    transitions: np.ndarray, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Draw ``s' ~ P(. | s, a)`` for arrays of states and actions (inverse-CDF sampling)."""
    cumulative = np.cumsum(transitions[states, actions], axis=-1)
    u = rng.random(states.shape)[..., None] * cumulative[..., -1:]
    nxt = (cumulative <= u).sum(axis=-1)
    return np.minimum(nxt, transitions.shape[0] - 1)


def sample_passive_transitions(
    mdp: GoalMDP, n_transitions: int, rng: np.random.Generator, episode_length: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """An action-free dataset ``{(s_tau, s_tau+1)}`` of ``n_transitions`` pairs (Section 2).

    The unknown behaviour policy picks actions uniformly at random; episodes of
    ``episode_length`` steps start in uniformly random states. Episodes are laid end to end, so a
    prefix of the arrays is a smaller dataset of the same kind (used to vary N with nested data).
    Actions are drawn to simulate and then thrown away.
    """
    n_episodes = max(1, -(-n_transitions // episode_length))
    state = rng.integers(0, mdp.n_states, size=n_episodes)
    froms = np.empty((n_episodes, episode_length), dtype=np.int64)
    tos = np.empty_like(froms)
    for k in range(episode_length):
        action = rng.integers(0, mdp.n_actions, size=n_episodes)
        nxt = sample_next_states(mdp.transitions, state, action, rng)
        froms[:, k], tos[:, k] = state, nxt
        state = nxt
    return froms.reshape(-1)[:n_transitions], tos.reshape(-1)[:n_transitions]


def transition_counts(states: np.ndarray, next_states: np.ndarray, n_states: int) -> np.ndarray:
    """``C[s, s']``: how often the pair ``(s, s')`` occurs in the passive data."""
    flat = np.bincount(states * n_states + next_states, minlength=n_states * n_states)
    return flat.reshape(n_states, n_states).astype(np.float64)
