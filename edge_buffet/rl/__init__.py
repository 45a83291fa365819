"""The Rainbow agent (extra ``train``: torch): C51, dueling, double Q, n-step returns,
epsilon-greedy, no prioritized replay (paper §III-B)."""
