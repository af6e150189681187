/*
 * A stand-in for the Jaco² command layer, for tests only. Written from the layout table in our
 * reference notes (x86-64 kinova-ros layout), not from the vendor headers; it exports the vendor's
 * function names and C calling conventions, so the ctypes binding and the worker can be run end to
 * end, and it records the raw bytes it receives so tests can check the marshalling byte for byte.
 *
 * Build: gcc -shared -fPIC -o libfake.so fake_kinova.c -ldl -lm
 *        [-DFAKE_ETHERNET -DKINOVA_PREFIX=Ethernet_ -DCOMM_LAYER='"EthCommLayerUbuntu.so"']
 *
 * Like the real library, InitAPI dlopens the comm layer by bare name (so it only resolves through
 * LD_LIBRARY_PATH / ld.so.cache) and returns 2002 when it cannot. Behaviour knobs (read by InitAPI):
 *   KINOVA_FAKE_SKIP_COMM_LAYER=1   do not dlopen the comm layer
 *   KINOVA_FAKE_INIT_CODE=<n>       InitAPI's return code (1015 = library fine, no arm)
 *   KINOVA_FAKE_SERIALS=a,b         serial numbers GetDevices reports (default one arm)
 *   KINOVA_FAKE_RETRACT_TYPE=<n>    QuickStatus.RetractType at start (1 = at Home; it becomes 5 once a
 *                                   goal moves the arm away from Home, 1 again after MoveHome)
 *   KINOVA_FAKE_STEP_M=<m>          how far the arm moves per GetCartesianPosition call (default 0.02)
 *   KINOVA_FAKE_STUCK=1             the arm never moves (an unreachable goal)
 *   KINOVA_FAKE_HOME_MS=<ms>        how long MoveHome blocks
 *   KINOVA_FAKE_POSE_ERROR_AT=<n>   the n-th GetCartesianPosition call returns 1022 (a USB hiccup)
 *   KINOVA_FAKE_LOG=<path>          append "<function> <hex of received bytes>" per call
 */
#include <dlfcn.h>
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#ifndef KINOVA_PREFIX
#define KINOVA_PREFIX
#endif
#ifndef COMM_LAYER
#define COMM_LAYER "USBCommLayerUbuntu.so"
#endif
#define CAT2(a, b) a##b
#define CAT(a, b) CAT2(a, b)
#define API(name) CAT(KINOVA_PREFIX, name)
#define STR2(x) #x
#define STR(x) STR2(x)

/* --- layouts (reference table; natural alignment, no packing) --------------------------------------- */

typedef struct { float X, Y, Z, ThetaX, ThetaY, ThetaZ; } CartesianInfo;
typedef struct { float Actuator1, Actuator2, Actuator3, Actuator4, Actuator5, Actuator6, Actuator7; } AngularInfo;
typedef struct { float Finger1, Finger2, Finger3; } FingersPosition;
typedef struct { CartesianInfo Coordinates; FingersPosition Fingers; } CartesianPosition;
typedef struct { AngularInfo Actuators; FingersPosition Fingers; } AngularPosition;
typedef struct {
    float speedParameter1, speedParameter2, speedParameter3;
    float forceParameter1, forceParameter2, forceParameter3;
    float accelerationParameter1, accelerationParameter2, accelerationParameter3;
} Limitation;
typedef struct {
    int Type; /* POSITION_TYPE */
    float Delay;
    CartesianInfo CartesianPosition;
    AngularInfo Actuators;
    int HandMode; /* HAND_MODE */
    FingersPosition Fingers;
} UserPosition;
typedef struct {
    UserPosition Position;
    int LimitationsActive;
    int SynchroType;
    Limitation Limitations;
} TrajectoryPoint;
typedef struct { unsigned int TrajectoryCount; float UsedPercentage; unsigned int MaxSize; } TrajectoryFIFO;
typedef struct {
    char SerialNumber[20];
    char Model[20];
    int VersionMajor, VersionMinor, VersionRelease, DeviceType, DeviceID;
} KinovaDevice;
typedef struct {
    unsigned char Finger1Status, Finger2Status, Finger3Status, RetractType, RetractComplexity, ControlEnableStatus,
        ControlActiveModule, ControlFrameType, CartesianFaultState, ForceControlStatus, CurrentLimitationStatus,
        RobotType, RobotEdition, TorqueSensorsStatus;
} QuickStatus;
typedef struct {
    float Voltage, Current, AccelerationX, AccelerationY, AccelerationZ;
    float ActuatorTemp1, ActuatorTemp2, ActuatorTemp3, ActuatorTemp4, ActuatorTemp5, ActuatorTemp6, ActuatorTemp7;
    float FingerTemp1, FingerTemp2, FingerTemp3;
} SensorsInfo;
typedef struct {
    short ButtonValue[16];
    float InclineLeftRight, InclineForwardBackward, Rotate, MoveLeftRight, MoveForwardBackward, PushPull;
} JoystickCommand;
typedef struct {
    char ClientID[20];
    char strings_20_to_80[3][20]; /* the table gives no names for these */
    char Model[20];
    int Laterality;
    float MaxTranslationVelocity, MaxOrientationVelocity, MaxTranslationAcceleration, MaxOrientationAcceleration;
    int words_120_to_144[6];
    UserPosition RetractPositions[20];
    int words_1664_to_1696[8];
    int FrameType;
    int Expansion[195];
} ClientConfigurations;
typedef struct {
    unsigned long localIpAddress, subnetMask, robotIpAddress;
    unsigned short localCmdport, localBcastPort, robotPort;
    unsigned long rxTimeOutInMs;
} EthernetCommConfig;

/* --- what the compiler says about them ------------------------------------------------------------------- */

#define SIZE(T) {"sizeof " #T, (long)sizeof(T)}, {"alignof " #T, (long)_Alignof(T)}
#define OFF(T, f) {"offsetof " #T "." #f, (long)offsetof(T, f)}

static const struct { const char *key; long value; } LAYOUT[] = {
    SIZE(CartesianInfo), OFF(CartesianInfo, X), OFF(CartesianInfo, Y), OFF(CartesianInfo, Z),
    OFF(CartesianInfo, ThetaX), OFF(CartesianInfo, ThetaY), OFF(CartesianInfo, ThetaZ),
    SIZE(AngularInfo), OFF(AngularInfo, Actuator1), OFF(AngularInfo, Actuator4), OFF(AngularInfo, Actuator7),
    SIZE(FingersPosition), OFF(FingersPosition, Finger1), OFF(FingersPosition, Finger2), OFF(FingersPosition, Finger3),
    SIZE(CartesianPosition), OFF(CartesianPosition, Coordinates), OFF(CartesianPosition, Fingers),
    OFF(CartesianPosition, Fingers.Finger3),
    SIZE(AngularPosition), OFF(AngularPosition, Actuators), OFF(AngularPosition, Fingers),
    SIZE(Limitation), OFF(Limitation, speedParameter1), OFF(Limitation, speedParameter2),
    OFF(Limitation, speedParameter3), OFF(Limitation, forceParameter1), OFF(Limitation, accelerationParameter3),
    SIZE(UserPosition), OFF(UserPosition, Type), OFF(UserPosition, Delay), OFF(UserPosition, CartesianPosition),
    OFF(UserPosition, CartesianPosition.ThetaZ), OFF(UserPosition, Actuators), OFF(UserPosition, Actuators.Actuator7),
    OFF(UserPosition, HandMode), OFF(UserPosition, Fingers), OFF(UserPosition, Fingers.Finger3),
    SIZE(TrajectoryPoint), OFF(TrajectoryPoint, Position), OFF(TrajectoryPoint, Position.HandMode),
    OFF(TrajectoryPoint, Position.Fingers.Finger1), OFF(TrajectoryPoint, LimitationsActive),
    OFF(TrajectoryPoint, SynchroType), OFF(TrajectoryPoint, Limitations),
    OFF(TrajectoryPoint, Limitations.speedParameter1), OFF(TrajectoryPoint, Limitations.speedParameter2),
    OFF(TrajectoryPoint, Limitations.accelerationParameter3),
    SIZE(TrajectoryFIFO), OFF(TrajectoryFIFO, TrajectoryCount), OFF(TrajectoryFIFO, UsedPercentage),
    OFF(TrajectoryFIFO, MaxSize),
    SIZE(KinovaDevice), OFF(KinovaDevice, SerialNumber), OFF(KinovaDevice, Model), OFF(KinovaDevice, VersionMajor),
    OFF(KinovaDevice, VersionMinor), OFF(KinovaDevice, VersionRelease), OFF(KinovaDevice, DeviceType),
    OFF(KinovaDevice, DeviceID),
    SIZE(QuickStatus), OFF(QuickStatus, Finger1Status), OFF(QuickStatus, RetractType),
    OFF(QuickStatus, ControlActiveModule), OFF(QuickStatus, CartesianFaultState), OFF(QuickStatus, RobotType),
    OFF(QuickStatus, TorqueSensorsStatus),
    SIZE(SensorsInfo), OFF(SensorsInfo, Voltage), OFF(SensorsInfo, ActuatorTemp1), OFF(SensorsInfo, ActuatorTemp7),
    OFF(SensorsInfo, FingerTemp3),
    SIZE(JoystickCommand), OFF(JoystickCommand, ButtonValue), OFF(JoystickCommand, InclineLeftRight),
    OFF(JoystickCommand, PushPull),
    SIZE(ClientConfigurations), OFF(ClientConfigurations, ClientID), OFF(ClientConfigurations, Model),
    OFF(ClientConfigurations, Laterality), OFF(ClientConfigurations, MaxTranslationVelocity),
    OFF(ClientConfigurations, MaxOrientationAcceleration), OFF(ClientConfigurations, RetractPositions),
    OFF(ClientConfigurations, FrameType), OFF(ClientConfigurations, Expansion),
    SIZE(EthernetCommConfig), OFF(EthernetCommConfig, localIpAddress), OFF(EthernetCommConfig, subnetMask),
    OFF(EthernetCommConfig, robotIpAddress), OFF(EthernetCommConfig, localCmdport),
    OFF(EthernetCommConfig, localBcastPort), OFF(EthernetCommConfig, robotPort),
    OFF(EthernetCommConfig, rxTimeOutInMs),
};

int fake_layout_count(void) { return (int)(sizeof LAYOUT / sizeof LAYOUT[0]); }
const char *fake_layout_key(int i) { return LAYOUT[i].key; }
long fake_layout_value(int i) { return LAYOUT[i].value; }

/* --- call recording -------------------------------------------------------------------------------------- */

#define MAX_CALLS 8192
#define MAX_BYTES 128
static struct { char name[64]; int length; unsigned char bytes[MAX_BYTES]; } calls[MAX_CALLS];
static int call_count;

static void record(const char *name, const void *bytes, int length) {
    if (length > MAX_BYTES) length = MAX_BYTES;
    if (call_count < MAX_CALLS) {
        snprintf(calls[call_count].name, sizeof calls[call_count].name, "%s%s", STR(KINOVA_PREFIX), name);
        calls[call_count].length = length;
        if (length > 0) memcpy(calls[call_count].bytes, bytes, (size_t)length);
        call_count++;
    }
    const char *path = getenv("KINOVA_FAKE_LOG");
    if (path && *path) {
        FILE *log = fopen(path, "a");
        if (log) {
            fprintf(log, "%s%s ", STR(KINOVA_PREFIX), name);
            for (int i = 0; i < length; i++) fprintf(log, "%02x", ((const unsigned char *)bytes)[i]);
            fputc('\n', log);
            fclose(log);
        }
    }
}

int fake_call_count(void) { return call_count; }
const char *fake_call_name(int i) { return (i >= 0 && i < call_count) ? calls[i].name : NULL; }
int fake_call_bytes(int i, unsigned char *out, int capacity) {
    if (i < 0 || i >= call_count) return -1;
    int n = calls[i].length < capacity ? calls[i].length : capacity;
    memcpy(out, calls[i].bytes, (size_t)n);
    return calls[i].length;
}

/* --- a very simple arm -------------------------------------------------------------------------------------- */

enum { READY_STANDBY = 1, NORMAL_STANDBY = 5 }; /* QuickStatus.RetractType: at Home / anywhere else */
enum { OK = 1, COMM_TIMEOUT = 1022, NO_DEVICE_FOUND = 1015, NOT_INITIALIZED = 1010, LOAD_COMM_DLL = 2002, API_NOT_INITIALIZED = 2101 };
static const float HOME[6] = {0.2123f, -0.2572f, 0.5096f, 1.6377f, 1.1132f, 0.1341f};

static int api_state; /* 0 closed, 1 initialised with an arm, 2 initialised without an arm */
static int control_type, retract_type, has_target, hand_target;
static float pose[6], target[6], fingers[3], finger_target[3];

static int env_int(const char *name, int fallback) {
    const char *v = getenv(name);
    return (v && *v) ? atoi(v) : fallback;
}

static int getter_code(void) { return api_state == 1 ? OK : api_state == 2 ? NO_DEVICE_FOUND : API_NOT_INITIALIZED; }
static int setter_code(void) { return api_state ? OK : API_NOT_INITIALIZED; } /* setters lie without an arm */

static int init_api(void) {
    if (!env_int("KINOVA_FAKE_SKIP_COMM_LAYER", 0) && !dlopen(COMM_LAYER, RTLD_NOW | RTLD_GLOBAL)) return LOAD_COMM_DLL;
    int code = env_int("KINOVA_FAKE_INIT_CODE", OK);
    if (code != OK && code != NO_DEVICE_FOUND) return code;
    api_state = code == OK ? 1 : 2;
    retract_type = env_int("KINOVA_FAKE_RETRACT_TYPE", READY_STANDBY);
    control_type = 0;
    has_target = 0;
    memcpy(pose, HOME, sizeof pose);
    if (retract_type != READY_STANDBY) pose[2] = 0.30f; /* somewhere else than home */
    memset(fingers, 0, sizeof fingers);
    return code;
}

int API(GetAPIVersion)(int response[3]) {
    record("GetAPIVersion", NULL, 0);
    response[0] = 5; response[1] = 2; response[2] = 0;
    return OK;
}

int API(InitAPI)(void) { record("InitAPI", NULL, 0); return init_api(); }

#ifdef FAKE_ETHERNET /* only the Ethernet library has it */
int API(InitEthernetAPI)(EthernetCommConfig *config) {
    record("InitEthernetAPI", config, (int)sizeof *config);
    return init_api();
}
#endif

int API(CloseAPI)(void) { record("CloseAPI", NULL, 0); api_state = 0; return OK; }

int API(GetDevices)(KinovaDevice devices[20], int *result) {
    record("GetDevices", NULL, 0);
    if (api_state != 1) { *result = api_state ? NOT_INITIALIZED : API_NOT_INITIALIZED; return 0; }
    const char *env = getenv("KINOVA_FAKE_SERIALS");
    char serials[512];
    snprintf(serials, sizeof serials, "%s", (env && *env) ? env : "PJ00900006509031-0");
    int count = 0;
    for (char *s = strtok(serials, ","); s && count < 20; s = strtok(NULL, ","), count++) {
        memset(&devices[count], 0, sizeof devices[count]);
        snprintf(devices[count].SerialNumber, sizeof devices[count].SerialNumber, "%s", s);
        snprintf(devices[count].Model, sizeof devices[count].Model, "JACO2 fake %d", count);
        devices[count].VersionMajor = 6; devices[count].VersionMinor = 2; devices[count].VersionRelease = 5;
        devices[count].DeviceType = 3; devices[count].DeviceID = 100 + count;
    }
    *result = OK;
    return count;
}

int API(SetActiveDevice)(KinovaDevice device) {
    record("SetActiveDevice", &device, (int)sizeof device);
    return api_state == 1 ? OK : api_state ? NOT_INITIALIZED : API_NOT_INITIALIZED;
}

int API(GetClientConfigurations)(ClientConfigurations *config) {
    record("GetClientConfigurations", NULL, 0);
    int code = getter_code();
    if (code != OK) return code;
    memset(config, 0, sizeof *config);
    snprintf(config->Model, sizeof config->Model, "Jaco2 fake");
    config->MaxTranslationVelocity = 0.2f;
    config->MaxOrientationVelocity = 0.6f;
    return OK;
}

int API(StartControlAPI)(void) { record("StartControlAPI", NULL, 0); return setter_code(); }
int API(StopControlAPI)(void) { record("StopControlAPI", NULL, 0); has_target = 0; return setter_code(); }
int API(EraseAllTrajectories)(void) { record("EraseAllTrajectories", NULL, 0); has_target = 0; return setter_code(); }
int API(SetCartesianControl)(void) { record("SetCartesianControl", NULL, 0); control_type = 0; return setter_code(); }

int API(GetControlType)(int *response) {
    record("GetControlType", NULL, 0);
    int code = getter_code();
    if (code == OK) *response = control_type;
    return code;
}

static int send_point(const char *name, TrajectoryPoint point) {
    record(name, &point, (int)sizeof point);
    int code = setter_code();
    if (code != OK || api_state != 1) return code;
    if (point.Position.Type == 1) {
        const CartesianInfo *c = &point.Position.CartesianPosition;
        float goal[6] = {c->X, c->Y, c->Z, c->ThetaX, c->ThetaY, c->ThetaZ};
        memcpy(target, goal, sizeof target);
        has_target = 1;
    }
    if (point.Position.HandMode == 1) {
        finger_target[0] = point.Position.Fingers.Finger1;
        finger_target[1] = point.Position.Fingers.Finger2;
        finger_target[2] = point.Position.Fingers.Finger3;
        hand_target = 1;
    }
    return OK;
}

int API(SendBasicTrajectory)(TrajectoryPoint point) { return send_point("SendBasicTrajectory", point); }
int API(SendAdvanceTrajectory)(TrajectoryPoint point) { return send_point("SendAdvanceTrajectory", point); }

static void advance(void) {
    if (hand_target) { memcpy(fingers, finger_target, sizeof fingers); hand_target = 0; }
    if (!has_target || env_int("KINOVA_FAKE_STUCK", 0)) return;
    const char *env = getenv("KINOVA_FAKE_STEP_M");
    float step = (env && *env) ? (float)atof(env) : 0.02f;
    for (int i = 0; i < 6; i++) {
        float limit = i < 3 ? step : 5.0f * step; /* radians per call for the angles */
        float d = target[i] - pose[i];
        pose[i] += fabsf(d) <= limit ? d : copysignf(limit, d);
        if (fabsf(pose[i] - HOME[i]) > 1e-3f) retract_type = NORMAL_STANDBY;
    }
}

static void write_fingers(FingersPosition *out) {
    out->Finger1 = fingers[0]; out->Finger2 = fingers[1]; out->Finger3 = fingers[2];
}

static void write_position(CartesianPosition *out, const float p[6]) {
    CartesianInfo *c = &out->Coordinates;
    c->X = p[0]; c->Y = p[1]; c->Z = p[2]; c->ThetaX = p[3]; c->ThetaY = p[4]; c->ThetaZ = p[5];
    write_fingers(&out->Fingers);
}

int API(GetCartesianPosition)(CartesianPosition *response) {
    static int reads;
    record("GetCartesianPosition", response, (int)sizeof *response); /* what the caller handed us */
    int code = getter_code();
    if (code == OK && ++reads == env_int("KINOVA_FAKE_POSE_ERROR_AT", 0)) code = COMM_TIMEOUT;
    if (code != OK) return code; /* like the real library: output left untouched */
    advance();
    write_position(response, pose);
    return OK;
}

int API(GetCartesianCommand)(CartesianPosition *response) {
    record("GetCartesianCommand", response, (int)sizeof *response);
    int code = getter_code();
    if (code != OK) return code;
    write_position(response, has_target ? target : pose);
    return OK;
}

int API(GetAngularCommand)(AngularPosition *response) {
    record("GetAngularCommand", response, (int)sizeof *response);
    int code = getter_code();
    if (code != OK) return code;
    AngularInfo a = {275.3f, 167.6f, 57.4f, 240.8f, 82.8f, 75.8f, 0.0f};
    response->Actuators = a;
    write_fingers(&response->Fingers);
    return OK;
}

int API(GetQuickStatus)(QuickStatus *response) {
    record("GetQuickStatus", response, (int)sizeof *response);
    int code = getter_code();
    if (code != OK) return code;
    memset(response, 0, sizeof *response);
    response->RetractType = (unsigned char)retract_type;
    response->ControlActiveModule = 4;
    response->RobotType = 3;
    return OK;
}

int API(MoveHome)(void) {
    record("MoveHome", NULL, 0);
    if (api_state == 0) return API_NOT_INITIALIZED;
    if (api_state == 2) for (;;) { struct timespec t = {1, 0}; nanosleep(&t, NULL); } /* the real one never returns */
    long ms = env_int("KINOVA_FAKE_HOME_MS", 0);
    struct timespec t = {ms / 1000, (ms % 1000) * 1000000L};
    nanosleep(&t, NULL);
    memcpy(pose, HOME, sizeof pose);
    has_target = 0;
    retract_type = READY_STANDBY;
    control_type = 0;
    return OK;
}

int API(InitFingers)(void) {
    record("InitFingers", NULL, 0);
    int code = getter_code();
    if (code != OK) return code;
    memset(fingers, 0, sizeof fingers);
    control_type = 1; /* the real one leaves angular control */
    return OK;
}
