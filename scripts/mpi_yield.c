/* libmpi_yield: blocking MPI calls that give the core away while they wait.
 *
 * MPICH's ch4 progress engine spins while a rank waits. With more ranks than cores
 * (the test suite's 4 ranks on a 2-core CI machine) the spinning ranks take the cores
 * the working ranks need, and a 4-rank run is 20x slower than it should be. This
 * library, put in front of MPICH with LD_PRELOAD (scripts/oversubscribe.sh), turns
 * each blocking call into its nonblocking form followed by a test loop that yields the
 * core (sched_yield, then 20 us sleeps). Only for oversubscribed runs: with a core per
 * rank it only adds latency. The calls covered are those mpi4py, PETSc and HDF5 use to
 * wait; anything else still spins but stays correct.
 */
#include <mpi.h>
#include <sched.h>
#include <time.h>

static double now_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e6 + ts.tv_nsec * 1e-3;
}

/* Called between tests of a pending request: yield the core for the first SPIN_US of
   the wait (cheap when no other rank wants it), then sleep NAP_NS at a time. */
#define SPIN_US 1000.0
#define NAP_NS 20000L
static void nap(int *k, double *t0) {
    if (*k == 0) *t0 = now_us();
    ++*k;
    if ((*k & 15) != 0 || now_us() - *t0 < SPIN_US) {
        sched_yield();
        return;
    }
    struct timespec ts = {0, NAP_NS};
    nanosleep(&ts, NULL);
}

/* Repeat the nonblocking test `test` (an MPI call that sets `done`-style outputs) until
   `done` holds or it fails, napping in between; returns from the enclosing function. */
#define POLL(test, done) do { int k_ = 0; double t0_ = 0.0; for (;;) { \
    int rc_ = (test); if (rc_ != MPI_SUCCESS || (done)) return rc_; nap(&k_, &t0_); } \
    } while (0)

static int wait_one(MPI_Request *r, MPI_Status *st) {
    int flag = 0;
    POLL(PMPI_Test(r, &flag, st), flag);
}

#define WAIT_FOR(start) do { MPI_Request q_; int rc_ = (start); \
    return rc_ != MPI_SUCCESS ? rc_ : wait_one(&q_, MPI_STATUS_IGNORE); } while (0)
#define WAIT_FOR_ST(start, st) do { MPI_Request q_; int rc_ = (start); \
    return rc_ != MPI_SUCCESS ? rc_ : wait_one(&q_, (st)); } while (0)

int MPI_Wait(MPI_Request *r, MPI_Status *st) { return wait_one(r, st); }

int MPI_Waitall(int n, MPI_Request r[], MPI_Status st[]) {
    int flag = 0;
    POLL(PMPI_Testall(n, r, &flag, st), flag);
}

int MPI_Waitany(int n, MPI_Request r[], int *idx, MPI_Status *st) {
    int flag = 0;
    POLL(PMPI_Testany(n, r, idx, &flag, st), flag);
}

/* *out is MPI_UNDEFINED (nonzero) when no request is active */
int MPI_Waitsome(int n, MPI_Request r[], int *out, int idx[], MPI_Status st[]) {
    POLL(PMPI_Testsome(n, r, out, idx, st), *out != 0);
}

int MPI_Probe(int src, int tag, MPI_Comm c, MPI_Status *st) {
    int flag = 0;
    POLL(PMPI_Iprobe(src, tag, c, &flag, st), flag);
}

int MPI_Mprobe(int src, int tag, MPI_Comm c, MPI_Message *m, MPI_Status *st) {
    int flag = 0;
    POLL(PMPI_Improbe(src, tag, c, &flag, m, st), flag);
}

int MPI_Barrier(MPI_Comm c) { WAIT_FOR(PMPI_Ibarrier(c, &q_)); }

/* point to point */
int MPI_Send(const void *b, int n, MPI_Datatype t, int d, int tag, MPI_Comm c) {
    WAIT_FOR(PMPI_Isend(b, n, t, d, tag, c, &q_)); }
int MPI_Send_c(const void *b, MPI_Count n, MPI_Datatype t, int d, int tag, MPI_Comm c) {
    WAIT_FOR(PMPI_Isend_c(b, n, t, d, tag, c, &q_)); }
int MPI_Ssend(const void *b, int n, MPI_Datatype t, int d, int tag, MPI_Comm c) {
    WAIT_FOR(PMPI_Issend(b, n, t, d, tag, c, &q_)); }
int MPI_Ssend_c(const void *b, MPI_Count n, MPI_Datatype t, int d, int tag, MPI_Comm c) {
    WAIT_FOR(PMPI_Issend_c(b, n, t, d, tag, c, &q_)); }
int MPI_Recv(void *b, int n, MPI_Datatype t, int s, int tag, MPI_Comm c, MPI_Status *st) {
    WAIT_FOR_ST(PMPI_Irecv(b, n, t, s, tag, c, &q_), st); }
int MPI_Recv_c(void *b, MPI_Count n, MPI_Datatype t, int s, int tag, MPI_Comm c,
               MPI_Status *st) {
    WAIT_FOR_ST(PMPI_Irecv_c(b, n, t, s, tag, c, &q_), st); }

static int sendrecv_wait(MPI_Request q[2], MPI_Status *st) {
    MPI_Status sts[2];
    int rc = MPI_Waitall(2, q, sts);
    if (st != MPI_STATUS_IGNORE) *st = sts[1];
    return rc;
}
int MPI_Sendrecv(const void *sb, int sn, MPI_Datatype st_, int d, int stag, void *rb, int rn,
                 MPI_Datatype rt, int s, int rtag, MPI_Comm c, MPI_Status *st) {
    MPI_Request q[2];
    int rc = PMPI_Irecv(rb, rn, rt, s, rtag, c, &q[1]);
    if (rc != MPI_SUCCESS) return rc;
    rc = PMPI_Isend(sb, sn, st_, d, stag, c, &q[0]);
    if (rc != MPI_SUCCESS) return rc;
    return sendrecv_wait(q, st);
}
int MPI_Sendrecv_c(const void *sb, MPI_Count sn, MPI_Datatype st_, int d, int stag, void *rb,
                   MPI_Count rn, MPI_Datatype rt, int s, int rtag, MPI_Comm c,
                   MPI_Status *st) {
    MPI_Request q[2];
    int rc = PMPI_Irecv_c(rb, rn, rt, s, rtag, c, &q[1]);
    if (rc != MPI_SUCCESS) return rc;
    rc = PMPI_Isend_c(sb, sn, st_, d, stag, c, &q[0]);
    if (rc != MPI_SUCCESS) return rc;
    return sendrecv_wait(q, st);
}

/* collectives, int and large-count forms */
int MPI_Allreduce(const void *s, void *r, int n, MPI_Datatype t, MPI_Op o, MPI_Comm c) {
    WAIT_FOR(PMPI_Iallreduce(s, r, n, t, o, c, &q_)); }
int MPI_Allreduce_c(const void *s, void *r, MPI_Count n, MPI_Datatype t, MPI_Op o,
                    MPI_Comm c) {
    WAIT_FOR(PMPI_Iallreduce_c(s, r, n, t, o, c, &q_)); }
int MPI_Reduce(const void *s, void *r, int n, MPI_Datatype t, MPI_Op o, int root,
               MPI_Comm c) {
    WAIT_FOR(PMPI_Ireduce(s, r, n, t, o, root, c, &q_)); }
int MPI_Reduce_c(const void *s, void *r, MPI_Count n, MPI_Datatype t, MPI_Op o, int root,
                 MPI_Comm c) {
    WAIT_FOR(PMPI_Ireduce_c(s, r, n, t, o, root, c, &q_)); }
int MPI_Bcast(void *b, int n, MPI_Datatype t, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Ibcast(b, n, t, root, c, &q_)); }
int MPI_Bcast_c(void *b, MPI_Count n, MPI_Datatype t, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Ibcast_c(b, n, t, root, c, &q_)); }
int MPI_Scan(const void *s, void *r, int n, MPI_Datatype t, MPI_Op o, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscan(s, r, n, t, o, c, &q_)); }
int MPI_Scan_c(const void *s, void *r, MPI_Count n, MPI_Datatype t, MPI_Op o, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscan_c(s, r, n, t, o, c, &q_)); }
int MPI_Exscan(const void *s, void *r, int n, MPI_Datatype t, MPI_Op o, MPI_Comm c) {
    WAIT_FOR(PMPI_Iexscan(s, r, n, t, o, c, &q_)); }
int MPI_Exscan_c(const void *s, void *r, MPI_Count n, MPI_Datatype t, MPI_Op o,
                 MPI_Comm c) {
    WAIT_FOR(PMPI_Iexscan_c(s, r, n, t, o, c, &q_)); }
int MPI_Allgather(const void *s, int sn, MPI_Datatype st, void *r, int rn, MPI_Datatype rt,
                  MPI_Comm c) {
    WAIT_FOR(PMPI_Iallgather(s, sn, st, r, rn, rt, c, &q_)); }
int MPI_Allgather_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r, MPI_Count rn,
                    MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Iallgather_c(s, sn, st, r, rn, rt, c, &q_)); }
int MPI_Allgatherv(const void *s, int sn, MPI_Datatype st, void *r, const int rn[],
                   const int d[], MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Iallgatherv(s, sn, st, r, rn, d, rt, c, &q_)); }
int MPI_Allgatherv_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r,
                     const MPI_Count rn[], const MPI_Aint d[], MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Iallgatherv_c(s, sn, st, r, rn, d, rt, c, &q_)); }
int MPI_Gather(const void *s, int sn, MPI_Datatype st, void *r, int rn, MPI_Datatype rt,
               int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Igather(s, sn, st, r, rn, rt, root, c, &q_)); }
int MPI_Gather_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r, MPI_Count rn,
                 MPI_Datatype rt, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Igather_c(s, sn, st, r, rn, rt, root, c, &q_)); }
int MPI_Gatherv(const void *s, int sn, MPI_Datatype st, void *r, const int rn[],
                const int d[], MPI_Datatype rt, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Igatherv(s, sn, st, r, rn, d, rt, root, c, &q_)); }
int MPI_Gatherv_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r,
                  const MPI_Count rn[], const MPI_Aint d[], MPI_Datatype rt, int root,
                  MPI_Comm c) {
    WAIT_FOR(PMPI_Igatherv_c(s, sn, st, r, rn, d, rt, root, c, &q_)); }
int MPI_Scatter(const void *s, int sn, MPI_Datatype st, void *r, int rn, MPI_Datatype rt,
                int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscatter(s, sn, st, r, rn, rt, root, c, &q_)); }
int MPI_Scatter_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r, MPI_Count rn,
                  MPI_Datatype rt, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscatter_c(s, sn, st, r, rn, rt, root, c, &q_)); }
int MPI_Scatterv(const void *s, const int sn[], const int d[], MPI_Datatype st, void *r,
                 int rn, MPI_Datatype rt, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscatterv(s, sn, d, st, r, rn, rt, root, c, &q_)); }
int MPI_Scatterv_c(const void *s, const MPI_Count sn[], const MPI_Aint d[], MPI_Datatype st,
                   void *r, MPI_Count rn, MPI_Datatype rt, int root, MPI_Comm c) {
    WAIT_FOR(PMPI_Iscatterv_c(s, sn, d, st, r, rn, rt, root, c, &q_)); }
int MPI_Alltoall(const void *s, int sn, MPI_Datatype st, void *r, int rn, MPI_Datatype rt,
                 MPI_Comm c) {
    WAIT_FOR(PMPI_Ialltoall(s, sn, st, r, rn, rt, c, &q_)); }
int MPI_Alltoall_c(const void *s, MPI_Count sn, MPI_Datatype st, void *r, MPI_Count rn,
                   MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Ialltoall_c(s, sn, st, r, rn, rt, c, &q_)); }
int MPI_Alltoallv(const void *s, const int sn[], const int sd[], MPI_Datatype st, void *r,
                  const int rn[], const int rd[], MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Ialltoallv(s, sn, sd, st, r, rn, rd, rt, c, &q_)); }
int MPI_Alltoallv_c(const void *s, const MPI_Count sn[], const MPI_Aint sd[],
                    MPI_Datatype st, void *r, const MPI_Count rn[], const MPI_Aint rd[],
                    MPI_Datatype rt, MPI_Comm c) {
    WAIT_FOR(PMPI_Ialltoallv_c(s, sn, sd, st, r, rn, rd, rt, c, &q_)); }
int MPI_Reduce_scatter_block(const void *s, void *r, int n, MPI_Datatype t, MPI_Op o,
                             MPI_Comm c) {
    WAIT_FOR(PMPI_Ireduce_scatter_block(s, r, n, t, o, c, &q_)); }
