"""Independent references for the paper's example, written from the equations only.

Nothing here uses formjax: the linear error system (14)/(16) is assembled block by
block from the adjacency, and the closed loop (1), (2), (5), (6) is a NumPy right-hand
side with explicit neighbour sums, for scipy's integrators.
"""

import numpy as np

PAPER_ADJ = np.array(
    [
        [0, 0, 0, 0, 0],
        [1, 0, 0, 1, 0],
        [0, 1, 0, 0, 0],
        [0, 0, 1, 0, 1],
        [1, 1, 0, 0, 0],
    ],
    dtype=float,
)
K0 = np.array([[0.0333, -0.6113]])
L0 = np.array([[0.0, 21.6926], [0.0, 1.6114]])

A0 = np.array([[-1.0, 1.0], [0.0, 0.0]])
B0 = np.array([[0.0], [1.0]])
F0 = np.array([[1.0, 1.0]])
S0 = np.array([[0.0, -0.1], [0.1, 0.0]])


def linear_error_matrix(adj, A, B, F, S, c, K, Lo):
    """(14)/(16) with gamma = 0, block by block: [e_1..e_N, w_til_1..w_til_N]."""
    N = adj.shape[0] - 1
    n, s = A.shape[0], S.shape[0]
    lap = np.zeros((N, N))
    for i in range(N):
        for j in range(N + 1):
            if j != i + 1 and adj[i + 1, j] > 0:
                lap[i, i] += adj[i + 1, j]
                if j > 0:
                    lap[i, j - 1] -= adj[i + 1, j]
    M = np.zeros((N * (n + s), N * (n + s)))
    off = N * n
    for i in range(N):
        ri = slice(i * n, (i + 1) * n)
        wi = slice(off + i * s, off + (i + 1) * s)
        M[ri, ri] += A
        M[ri, wi] -= B @ F
        M[wi, wi] += S
        for j in range(N):
            rj = slice(j * n, (j + 1) * n)
            wj = slice(off + j * s, off + (j + 1) * s)
            M[ri, rj] += c * lap[i, j] * (B @ K)
            M[wi, wj] -= lap[i, j] * (Lo @ B @ F)
    return M


def numpy_rhs(adj, A, B, F, S, c, K, Lo, g, radius=1.0, omega=1.0):
    """Right-hand side of (1), (2), (5), (6) for the paper's ring formation, in NumPy."""
    N = adj.shape[0] - 1
    n, s = A.shape[0], S.shape[0]
    phases = np.arange(N) * np.pi / 2
    bbar = np.linalg.pinv(B)

    def d_and_rate(t):
        ang = omega * t + phases
        d = radius * np.stack([np.sin(ang) - np.cos(ang), 2 * np.sin(ang)], axis=1)
        dd = radius * omega * np.stack([np.cos(ang) + np.sin(ang), 2 * np.cos(ang)], axis=1)
        return d, dd

    def rhs(t, y):
        x0 = y[:n]
        x = y[n : n + N * n].reshape(N, n)
        w = y[n + N * n : n + N * (n + s)].reshape(N, s)
        eta = y[n + N * (n + s) :].reshape(N, s)
        d, dd = d_and_rate(t)
        xs = np.vstack([x0, x])  # agent 0 = leader
        ds = np.vstack([np.zeros(n), d])
        z = np.zeros((N, n))
        for i in range(1, N + 1):
            for j in range(N + 1):
                z[i - 1] += adj[i, j] * ((xs[i] - ds[i]) - (xs[j] - ds[j]))
        dx = np.zeros((N, n))
        deta = np.zeros((N, s))
        for i in range(N):
            zsum = np.zeros(n)
            for j in range(N):
                lij = adj[i + 1].sum() if i == j else -adj[i + 1, j + 1]
                zsum += lij * z[j]
            w_hat = eta[i] + Lo @ z[i]
            v = bbar @ (dd[i] - A @ d[i])
            u = c * K @ z[i] + v - F @ w_hat
            dx[i] = A @ x[i] + B @ u + g * np.sin(x[i]) + B @ F @ w[i]
            deta[i] = S @ eta[i] + (S @ Lo - Lo @ A) @ z[i] - c * Lo @ B @ K @ zsum
        dw = w @ S.T
        dx0 = A @ x0 + g * np.sin(x0)
        return np.concatenate([dx0, dx.ravel(), dw.ravel(), deta.ravel()])

    return rhs


def ring(t, N=4, radius=1.0, omega=1.0):
    """d_i(t) and d_i'(t) of Section 5 with phases (i - 1) pi / 2, shape (N, 2) each."""
    ang = omega * t + np.arange(N) * np.pi / 2
    d = radius * np.stack([np.sin(ang) - np.cos(ang), 2 * np.sin(ang)], axis=1)
    dd = radius * omega * np.stack([np.cos(ang) + np.sin(ang), 2 * np.cos(ang)], axis=1)
    return d, dd


def laplacian_block(adj):
    """L1 from its definition l_ii = sum_j a_ij, l_ij = -a_ij (followers only)."""
    N = adj.shape[0] - 1
    out = np.zeros((N, N))
    for i in range(N):
        for j in range(N + 1):
            if j != i + 1:
                out[i, i] += adj[i + 1, j]
                if j > 0:
                    out[i, j - 1] -= adj[i + 1, j]
    return out
