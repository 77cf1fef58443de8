// Forward kinematics (torchtrack/body/kinematics.py).
#include "common.h"

namespace {

// Forward kinematics by the product of exponentials (torchtrack/body/kinematics.py:
// forward_kinematics, with twists.exp_from_terms and twists.adjoint_apply). pose (B, D);
// terms (3, D, 4, 4) as twists.exp_terms; order (D,) the DOFs with every parent before its
// children; parent (D,) the parent DOF or -1; xi (D, 6) rest twists; part_dof (P,);
// rest_frames (P, 4, 4); joint_part (J,); rest_joints (J, 3). Out: motions, frames (B, P, 4, 4),
// joints (B, J, 3), twists (B, D, 6). Transforms are affine: bottom rows (0, 0, 0, 1).
template <typename T>
void forward_kinematics(const T* pose, const T* terms, const int64_t* order, const int64_t* parent, const T* xi,
                        const int64_t* part_dof, const T* rest_frames, const int64_t* joint_part, const T* rest_joints,
                        int64_t B, int64_t D, int64_t P, int64_t J, T* motions, T* frames, T* joints, T* twists) {
    std::vector<T> G(D * 12);                                      // per DOF: the top 3 x 4 rows
    static const T I[12] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0};
    for (int64_t b = 0; b < B; ++b) {
        for (int64_t o = 0; o < D; ++o) {
            const int64_t k = order[o];
            const T th = pose[b * D + k], s = std::sin(th), c1 = 1 - std::cos(th);
            const T *T0 = terms + k * 16, *T1 = terms + (D + k) * 16, *T2 = terms + (2 * D + k) * 16;
            T E[12];
            for (int i = 0; i < 12; ++i) E[i] = I[i] + s * T0[i] + c1 * T1[i] + th * T2[i];
            const T* Gp = parent[k] >= 0 ? G.data() + parent[k] * 12 : I;
            T* Gk = G.data() + k * 12;
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 4; ++c)
                    Gk[r * 4 + c] = Gp[r * 4] * E[c] + Gp[r * 4 + 1] * E[4 + c] + Gp[r * 4 + 2] * E[8 + c] +
                                    (c == 3 ? Gp[r * 4 + 3] : T(0));
            // the world twist Ad(G_parent) xi: w' = R w, v' = R v + p x w'
            const T* x = xi + k * 6;
            T Rv[3], Rw[3];
            for (int r = 0; r < 3; ++r) {
                Rv[r] = Gp[r * 4] * x[0] + Gp[r * 4 + 1] * x[1] + Gp[r * 4 + 2] * x[2];
                Rw[r] = Gp[r * 4] * x[3] + Gp[r * 4 + 1] * x[4] + Gp[r * 4 + 2] * x[5];
            }
            const T p0 = Gp[3], p1 = Gp[7], p2 = Gp[11];
            T* tw = twists + (b * D + k) * 6;
            tw[0] = Rv[0] + (p1 * Rw[2] - p2 * Rw[1]);
            tw[1] = Rv[1] + (p2 * Rw[0] - p0 * Rw[2]);
            tw[2] = Rv[2] + (p0 * Rw[1] - p1 * Rw[0]);
            tw[3] = Rw[0]; tw[4] = Rw[1]; tw[5] = Rw[2];
        }
        for (int64_t p = 0; p < P; ++p) {
            const T* Gm = G.data() + part_dof[p] * 12;
            T* m = motions + (b * P + p) * 16;
            T* f = frames + (b * P + p) * 16;
            const T* Fr = rest_frames + p * 16;
            for (int i = 0; i < 12; ++i) m[i] = Gm[i];
            m[12] = m[13] = m[14] = 0; m[15] = 1;
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 4; ++c)
                    f[r * 4 + c] = Gm[r * 4] * Fr[c] + Gm[r * 4 + 1] * Fr[4 + c] + Gm[r * 4 + 2] * Fr[8 + c] +
                                   Gm[r * 4 + 3] * Fr[12 + c];
            f[12] = f[13] = f[14] = 0; f[15] = 1;
        }
        for (int64_t j = 0; j < J; ++j) {
            const T* Gm = G.data() + part_dof[joint_part[j]] * 12;
            const T* q = rest_joints + j * 3;
            for (int r = 0; r < 3; ++r)
                joints[(b * J + j) * 3 + r] = (Gm[r * 4] * q[0] + Gm[r * 4 + 1] * q[1] + Gm[r * 4 + 2] * q[2]) + Gm[r * 4 + 3];
        }
    }
}

}  // namespace

// The C entry points, one per kernel and float type (T, suffix X).
#define EXPORTS(T, X)                                                                                                \
    void forward_kinematics_##X(const T* pose, const T* terms, const int64_t* order, const int64_t* parent,       \
                                const T* xi, const int64_t* part_dof, const T* rf, const int64_t* jp, const T* rj, \
                                int64_t B, int64_t D, int64_t P, int64_t J, T* m, T* f, T* j, T* tw) {            \
        forward_kinematics(pose, terms, order, parent, xi, part_dof, rf, jp, rj, B, D, P, J, m, f, j, tw);        \
    }

#define SIGNATURES(X) \
    TORCHTRACK_SIGNATURE(forward_kinematics_##X)

TORCHTRACK_INSTANTIATE(EXPORTS, SIGNATURES)
