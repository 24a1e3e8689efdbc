// Makes MuJoCo's fatal errors recoverable.
//
// MuJoCo reports a fatal error by calling `mju_user_error`; if that handler returns, MuJoCo carries on in a
// state it considers impossible, and without a handler it calls exit(). Unwinding a Rust panic through C
// frames is undefined behaviour, so the handler below longjmps back to the C frame that made the call. Only
// C frames lie between setjmp and longjmp, which is what makes the jump defined. The caller then treats the
// mjData as poisoned until it is reset.
#include <setjmp.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <mujoco/mujoco.h>

#define FQL_ERR_LEN 1024

static _Thread_local jmp_buf* fql_target = NULL;
static _Thread_local char fql_message[FQL_ERR_LEN];

static void fql_error_handler(const char* msg) {
  strncpy(fql_message, msg ? msg : "(no message)", FQL_ERR_LEN - 1);
  fql_message[FQL_ERR_LEN - 1] = '\0';
  if (fql_target) {
    longjmp(*fql_target, 1);
  }
  // An error outside a guarded call: nothing can be recovered, and returning into MuJoCo is unsafe.
  fprintf(stderr, "fql: fatal MuJoCo error outside a guarded call: %s\n", fql_message);
  abort();
}

void fql_install_error_handler(void) { mju_user_error = fql_error_handler; }

const char* fql_last_error(void) { return fql_message; }

#define GUARDED(body)            \
  jmp_buf here;                  \
  jmp_buf* outer = fql_target;   \
  if (setjmp(here) != 0) {       \
    fql_target = outer;          \
    return -1;                   \
  }                              \
  fql_target = &here;            \
  body;                          \
  fql_target = outer;            \
  return 0;

int fql_step(const mjModel* m, mjData* d, int nstep) {
  GUARDED(for (int i = 0; i < nstep; i++) mj_step(m, d))
}

int fql_forward(const mjModel* m, mjData* d) { GUARDED(mj_forward(m, d)) }

int fql_kinematics(const mjModel* m, mjData* d) { GUARDED(mj_kinematics(m, d)) }

int fql_rne_post_constraint(const mjModel* m, mjData* d) { GUARDED(mj_rnePostConstraint(m, d)) }

int fql_reset_data(const mjModel* m, mjData* d) { GUARDED(mj_resetData(m, d)) }

int fql_make_data(const mjModel* m, mjData** out) { GUARDED(*out = mj_makeData(m)) }

int fql_copy_model(const mjModel* m, mjModel** out) { GUARDED(*out = mj_copyModel(NULL, m)) }

int fql_load_xml(const char* filename, char* error, int error_sz, mjModel** out) {
  GUARDED(*out = mj_loadXML(filename, NULL, error, error_sz))
}

// Loads `filename` (MJCF or URDF) and writes it back as MJCF to `mjcf`. mj_saveLastXML writes the model
// loaded last by any thread, so the Rust caller holds one lock across both calls.
// The model is handed back in `out` (null if it did not load; the caller deletes it).
int fql_load_and_save_xml(const char* filename, const char* mjcf, char* error, int error_sz, int* saved, mjModel** out) {
  GUARDED(
    *out = mj_loadXML(filename, NULL, error, error_sz);
    *saved = 0;
    if (*out) {
      *saved = mj_saveLastXML(mjcf, *out, error, error_sz);
    })
}
