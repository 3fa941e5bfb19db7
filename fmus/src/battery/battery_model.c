/* The battery's hour, written once for both FMI versions: the equations of
 * twin.components.battery (Battery.hour, window, rule_p_mw, _next_window and the
 * constructor's checks and clamps), in the same order of operations, so that the FMU's
 * outputs equal the native battery's bit for bit. Built with -ffp-contract=off: a fused
 * multiply-add would round differently from numpy. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define BATTERY_VARIABLE_TABLE   /* battery_variables.h then gives names, causalities, starts */
#include "battery_model.h"

#define V(name) (s->v[BATTERY_##name])

/* numpy's maximum, minimum and clip of one value (np.clip is minimum(maximum(x, lo), hi)):
 * a NaN on either side comes through, as it does there. */
static double np_max(double a, double b) { return isnan(a) ? a : (a > b ? a : b); }
static double np_min(double a, double b) { return isnan(a) ? a : (a < b ? a : b); }
static double clip(double x, double lo, double hi) { return np_min(np_max(x, lo), hi); }

/* The shortest text that reads back as x, written as Python writes a float (positional
 * from 1e-4 up to 1e16); buf holds 32. */
static const char *num(double x, char *buf) {
    if (!isfinite(x) || x == 0) {
        snprintf(buf, 32, "%g", x);
        return buf;
    }
    int digits = 1;
    for (; digits < 17; digits++) {
        snprintf(buf, 32, "%.*e", digits - 1, x);
        if (strtod(buf, NULL) == x) break;
    }
    snprintf(buf, 32, "%.*e", digits - 1, x);
    int exponent = atoi(strchr(buf, 'e') + 1);
    if (exponent >= -4 && exponent < 16)
        snprintf(buf, 32, "%.*f", digits - 1 - exponent > 0 ? digits - 1 - exponent : 0, x);
    return buf;
}

/* Problems collected into one message, joined by "; " as the native constructor joins them. */
typedef struct {
    char text[1024];
    size_t len;
    int count;
} problems;

static void problem(problems *p, int ok, const char *format, ...) {
    if (ok || p->len >= sizeof p->text - 1) return;
    if (p->count++ > 0) p->len += (size_t)snprintf(p->text + p->len, sizeof p->text - p->len, "; ");
    if (p->len >= sizeof p->text - 1) return;
    va_list args;
    va_start(args, format);
    p->len += (size_t)vsnprintf(p->text + p->len, sizeof p->text - p->len, format, args);
    va_end(args);
    if (p->len > sizeof p->text - 1) p->len = sizeof p->text - 1;
}

static int fail(const battery_log *log, const char *format, ...) {
    char message[1024];
    va_list args;
    va_start(args, format);
    vsnprintf(message, sizeof message, format, args);
    va_end(args);
    if (log && log->error) log->error(log->env, message);
    return -1;
}

/* The native constructor's checks, in its order and with its texts. */
static void check_parameters(const battery_state *s, problems *p) {
    char a[32], b[32], c[32];
    problem(p, V(E_MAX_MWH) > 0, "e_max_mwh: must be > 0, got %s", num(V(E_MAX_MWH), a));
    problem(p, V(S_MAX_MVA) > 0, "s_max_mva: must be > 0, got %s", num(V(S_MAX_MVA), a));
    problem(p, V(P_CHARGE_MAX_MW) >= 0, "p_charge_max_mw: must be >= 0, got %s",
            num(V(P_CHARGE_MAX_MW), a));
    problem(p, V(P_DISCHARGE_MAX_MW) >= 0, "p_discharge_max_mw: must be >= 0, got %s",
            num(V(P_DISCHARGE_MAX_MW), a));
    problem(p, 0 < V(ETA_CHARGE) && V(ETA_CHARGE) <= 1,
            "eta_charge: must be in (0, 1], got %s", num(V(ETA_CHARGE), a));
    problem(p, 0 < V(ETA_DISCHARGE) && V(ETA_DISCHARGE) <= 1,
            "eta_discharge: must be in (0, 1], got %s", num(V(ETA_DISCHARGE), a));
    problem(p, 0 <= V(SOC_MIN) && V(SOC_MIN) <= V(SOC_MAX) && V(SOC_MAX) <= 1,
            "soc_min: must satisfy 0 <= soc_min <= soc_max <= 1, got %s, %s",
            num(V(SOC_MIN), a), num(V(SOC_MAX), b));
    problem(p, V(SOC_MIN) <= V(SOC_INITIAL) && V(SOC_INITIAL) <= V(SOC_MAX),
            "soc_initial: must be in soc_min..soc_max (%s..%s), got %s",
            num(V(SOC_MIN), a), num(V(SOC_MAX), b), num(V(SOC_INITIAL), c));
    problem(p, 0 <= V(SELF_DISCHARGE_PER_H) && V(SELF_DISCHARGE_PER_H) < 1,
            "self_discharge_per_h: must be in [0, 1), got %s", num(V(SELF_DISCHARGE_PER_H), a));
    if (p->count == 0) {
        /* the charge must be able to make up self-discharge at soc_min */
        double need = V(SELF_DISCHARGE_PER_H) * V(SOC_MIN) * V(E_MAX_MWH) / V(ETA_CHARGE);
        problem(p, V(P_CHARGE_MAX_MW) >= need,
                "p_charge_max_mw: must make up self-discharge at soc_min, >= %g", need);
    }
}

/* Battery.window: the hour's self-discharge (MWh) and charge and discharge limits (MW). */
typedef struct {
    double loss, c_min, c_max, d_max;
} window;

static window window_of(const battery_state *s, double e, double dt_h) {
    window w;
    w.loss = V(SELF_DISCHARGE_PER_H) * dt_h * e;
    double e0 = e - w.loss;
    w.c_max = clip((s->e_hi_mwh - e0) / (V(ETA_CHARGE) * dt_h), 0.0, s->p_charge_max_mw);
    w.c_min = clip((s->e_min_mwh - e0) / (V(ETA_CHARGE) * dt_h), 0.0, w.c_max);
    w.d_max = clip((e0 - s->e_min_mwh) * V(ETA_DISCHARGE) / dt_h, 0.0, s->p_discharge_max_mw);
    return w;
}

/* Battery._outputs and _next_window: the outputs of an hour that leaves e stored. */
static void publish(battery_state *s, double e, double p, double q, double charge,
                    double discharge, double self_discharge_mw) {
    window next = window_of(s, e, 1.0);
    V(P_MW) = p;
    V(Q_MVAR) = q;
    V(P_CHARGE_MW) = charge;
    V(P_DISCHARGE_MW) = discharge;
    V(SELF_DISCHARGE_MW) = self_discharge_mw;
    V(E_MWH) = e;
    V(SOC) = e / V(E_MAX_MWH);
    V(P_LO_MW) = -next.c_max;
    V(P_HI_MW) = next.c_min > 0 ? -next.c_min : next.d_max;
}

/* The constructor's derived values and Battery._setup: stored soc_initial, nothing flowing. */
static void begin(battery_state *s) {
    s->e_min_mwh = V(SOC_MIN) * V(E_MAX_MWH);
    s->e_hi_mwh = V(SOC_MAX) * V(E_MAX_MWH);
    /* Python's min(a, b) is b only where b < a */
    s->p_charge_max_mw = V(S_MAX_MVA) < V(P_CHARGE_MAX_MW) ? V(S_MAX_MVA) : V(P_CHARGE_MAX_MW);
    s->p_discharge_max_mw =
        V(S_MAX_MVA) < V(P_DISCHARGE_MAX_MW) ? V(S_MAX_MVA) : V(P_DISCHARGE_MAX_MW);
    publish(s, V(SOC_INITIAL) * V(E_MAX_MWH), 0.0, 0.0, 0.0, 0.0, 0.0);
}

/* Battery.rule_p_mw: charge from an export, discharge what the import exceeds the peak. */
static double rule_p_mw(const battery_state *s) {
    double import_mw = V(LOAD_MW) + V(P_LOSS_MW) - V(RENEWABLE_MW) - V(THERMAL_MW);
    return import_mw < 0 ? import_mw : np_max(import_mw - V(PEAK_IMPORT_MW), 0.0);
}

/* Battery.hour: dt_h hours from the stored energy with the inputs as they are set. */
static void hour(battery_state *s, double dt_h) {
    double e = V(E_MWH);
    window w = window_of(s, e, dt_h);
    double e0 = e - w.loss;
    double want = isnan(V(P_SET_MW)) ? rule_p_mw(s) : V(P_SET_MW);
    double p = clip(want, -w.c_max, w.d_max);
    if (w.c_min > 0) p = -np_max(w.c_min, -p);                  /* make up self-discharge */
    double charge = np_max(-p, 0.0), discharge = np_max(p, 0.0);
    double e_new = e0 + V(ETA_CHARGE) * charge * dt_h - discharge * dt_h / V(ETA_DISCHARGE);
    e_new = clip(e_new, s->e_min_mwh, s->e_hi_mwh);              /* rounding only */
    double q_room = sqrt(np_max(V(S_MAX_MVA) * V(S_MAX_MVA) - p * p, 0.0));
    double q_want = isnan(V(Q_SET_MVAR)) ? V(Q_RULE_MVAR) : V(Q_SET_MVAR);
    publish(s, e_new, p, clip(q_want, -q_room, q_room), charge, discharge, w.loss / dt_h);
}

/* -- the life cycle ------------------------------------------------------------------- */

void battery_instantiate(battery_state *s) {
    memset(s, 0, sizeof *s);
    memcpy(s->v, battery_starts, sizeof s->v);
    s->phase = BATTERY_INSTANTIATED;
    begin(s);                       /* the start values are valid: outputs show their hour 0 */
}

int battery_enter_initialization(battery_state *s, double start_time_s) {
    if (s->phase != BATTERY_INSTANTIATED) return -1;
    V(TIME) = start_time_s;
    s->phase = BATTERY_INITIALIZATION;
    return 0;
}

int battery_exit_initialization(battery_state *s, const battery_log *log) {
    if (s->phase != BATTERY_INITIALIZATION)
        return fail(log, "exitInitializationMode: not in initialization mode");
    problems p = {.len = 0, .count = 0};
    check_parameters(s, &p);
    if (p.count > 0) return fail(log, "%s", p.text);
    begin(s);
    s->phase = BATTERY_STEPPING;
    return 0;
}

int battery_do_step(battery_state *s, double t_s, double h_s, const battery_log *log) {
    char a[32], b[32];
    if (s->phase != BATTERY_STEPPING)
        return fail(log, "doStep at t = %s s: initialization is not finished", num(t_s, a));
    if (!(h_s > 0) || !isfinite(h_s))
        return fail(log, "doStep at t = %s s: the step must be a finite number of seconds "
                    "> 0, got h = %s", num(t_s, a), num(h_s, b));
    static const int checked[] = {BATTERY_LOAD_MW, BATTERY_RENEWABLE_MW, BATTERY_THERMAL_MW,
                                  BATTERY_P_LOSS_MW};
    problems p = {.len = 0, .count = 0};
    for (size_t k = 0; k < sizeof checked / sizeof checked[0]; k++) {
        double x = s->v[checked[k]];
        problem(&p, isfinite(x), "input %s is %s", battery_names[checked[k]], num(x, a));
    }
    if (p.count > 0)
        return fail(log, "doStep at t = %s s: %s; these inputs need finite values (MW)",
                    num(t_s, b), p.text);
    hour(s, h_s / 3600.0);          /* one twin hour is one step of 3600 s */
    V(TIME) = t_s + h_s;
    return 0;
}

/* -- values ----------------------------------------------------------------------------- */

int battery_get(battery_state *s, const unsigned vr[], size_t n, double value[],
                const battery_log *log) {
    for (size_t i = 0; i < n; i++)
        if (vr[i] >= BATTERY_N_VARS) return fail(log, "no variable has value reference %u", vr[i]);
    if (s->phase == BATTERY_INITIALIZATION) {
        /* outputs asked for during initialization follow the parameters set so far */
        problems p = {.len = 0, .count = 0};
        check_parameters(s, &p);
        if (p.count == 0) begin(s);
    }
    for (size_t i = 0; i < n; i++) value[i] = s->v[vr[i]];
    return 0;
}

int battery_set(battery_state *s, const unsigned vr[], size_t n, const double value[],
                const battery_log *log) {
    /* every value reference is checked before any value is written */
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= BATTERY_N_VARS) return fail(log, "no variable has value reference %u", vr[i]);
        battery_causality c = battery_causalities[vr[i]];
        const char *name = battery_names[vr[i]];
        if (c == BATTERY_PARAMETER && s->phase > BATTERY_INITIALIZATION)
            return fail(log, "%s: a fixed parameter, set only before initialization ends", name);
        if (c == BATTERY_INPUT && s->phase == BATTERY_TERMINATED)
            return fail(log, "%s: the instance is terminated", name);
        if (c != BATTERY_PARAMETER && c != BATTERY_INPUT)
            return fail(log, "%s: not settable (only parameters and inputs are)", name);
    }
    for (size_t i = 0; i < n; i++) s->v[vr[i]] = value[i];
    return 0;
}

/* -- FMU states as bytes: the token (which build of the model), then the state ------------ */

size_t battery_serialized_size(void) { return sizeof BATTERY_TOKEN - 1 + sizeof(battery_state); }

void battery_serialize(const battery_state *s, unsigned char *bytes) {
    memcpy(bytes, BATTERY_TOKEN, sizeof BATTERY_TOKEN - 1);
    memcpy(bytes + sizeof BATTERY_TOKEN - 1, s, sizeof *s);
}

int battery_deserialize(battery_state *s, const unsigned char *bytes, size_t size,
                        const battery_log *log) {
    size_t head = sizeof BATTERY_TOKEN - 1;
    if (size != battery_serialized_size() || memcmp(bytes, BATTERY_TOKEN, head) != 0)
        return fail(log, "deserialize: %zu bytes that are not a state of this battery "
                    "(%s, %zu bytes)", size, BATTERY_TOKEN, battery_serialized_size());
    battery_state read;
    memcpy(&read, bytes + head, sizeof read);      /* padding too: the bytes are the state's */
    if (read.phase < BATTERY_INSTANTIATED || read.phase > BATTERY_TERMINATED)
        return fail(log, "deserialize: the state's phase %d is not one of this battery's", read.phase);
    memcpy(s, &read, sizeof read);
    return 0;
}
